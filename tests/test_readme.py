"""The README's configuration table and the [links] table in config/links.py state the code's
defaults: parse both tables and compare each key with its dataclass field, so that a
changed default fails here until the documentation says it too."""

import dataclasses
import itertools
import math
import re
import tomllib
from pathlib import Path

import pytest

from zformation.config import DEFAULT_RANGE, SECTIONS, TABLES, links
from zformation.config.links import LinkParams

README = Path(__file__).resolve().parent.parent / "README.md"
NO_DEFAULT = object()  # "required" in the README, a dataclass field without a default
# [[obstacles]] has no defaults (every key of each type is required); [links] points to the
# table in config/links.py, checked below.
OTHER_TABLES = {"obstacles", "links"}


def _section_rows() -> dict[str, str]:
    """{section: the keys cell} of the README's "Configuration" table."""
    text = README.read_text(encoding="utf-8")
    table = text.split("## Configuration", 1)[1].split("\n## ", 1)[0]
    rows = {}
    for line in table.splitlines():
        match = re.fullmatch(r"\| `\[+(\w+)\]+` \| (.*) \|", line)
        if match:
            rows[match.group(1)] = match.group(2)
    return rows


def _literal(text: str) -> object:
    """The value a README default starts with: a TOML value, "none" or "required"."""
    if text.startswith("none"):
        return None
    if text.startswith("required"):
        return NO_DEFAULT
    if text.startswith("["):
        depths = itertools.accumulate({"[": 1, "]": -1}.get(c, 0) for c in text)
        token = text[:next(k for k, depth in enumerate(depths) if depth == 0) + 1]
    elif text.startswith('"'):
        token = text[:text.index('"', 1) + 1]
    else:
        token = re.match(r"[^\s,:;)]+", text).group(0)
    return tomllib.loads(f"v = {token}")["v"]


def _stated_defaults(cell: str) -> dict[str, object]:
    """{key: default} for every `key` (default …) of a README cell."""
    return {key: _literal(rest) for key, rest in re.findall(r"`(\w+)` \(([^`]*)", cell)}


def _tuples(value: object) -> object:
    return tuple(_tuples(v) for v in value) if isinstance(value, list | tuple) else value


def _code_default(cls: type, f: dataclasses.Field) -> object:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return NO_DEFAULT


def test_every_section_has_a_row():
    assert set(_section_rows()) == set(SECTIONS)
    assert set(TABLES) | OTHER_TABLES == set(SECTIONS)


@pytest.mark.parametrize("section", sorted(TABLES))
def test_readme_states_the_code_defaults(section):
    cls, parsers = TABLES[section]
    stated = _stated_defaults(_section_rows()[section])
    names = [f.name for f in dataclasses.fields(cls)]
    assert sorted(parsers) == sorted(names), "the parser table and the dataclass differ"
    assert sorted(stated) == sorted(names), f"README [{section}] keys differ from the code"
    for f in dataclasses.fields(cls):
        assert _tuples(stated[f.name]) == _code_default(cls, f), f"{section}.{f.name}"


def test_readme_states_both_table_one_interaction_ranges():
    cell = _section_rows()["control"]
    said = re.search(r"`interaction_range` \(([^`]*)\)", cell).group(1)
    for law in DEFAULT_RANGE.values():
        assert f"{law:g} m" in said


def _links_table() -> dict[str, str]:
    """{key: default} from the reStructuredText table of config/links.py's docstring."""
    rows = re.findall(r"^``(\w+)``\s+(\S+(?: - \w+)?)\s", links.__doc__, flags=re.MULTILINE)
    return dict(rows)


def test_links_docstring_states_the_link_defaults():
    stated = _links_table()
    assert sorted(stated) == sorted(f.name for f in dataclasses.fields(LinkParams))
    for f in dataclasses.fields(LinkParams):
        text = stated[f.name]
        value = None if re.fullmatch(r"1 - \w+", text) else tomllib.loads(f"v = {text}")["v"]
        assert value == f.default, f"links.{f.name}: docstring {text}, code {f.default}"
    assert LinkParams().range == math.inf
