"""The project's import rule, checked with `ast` on every module of the package.

The graph points one way: cli → nodes / sim / analysis → net / control / runlog → config
and its pieces. "Config pieces" are config.py and the pure modules it is built from (the
types it parses into and the parsers of their own tables); they import no other zformation
module, so a module that uses `Config` can never be imported by config. Within a layer any
import is allowed as long as the whole graph has no cycle. Every import counts: a
function-level import (allowed only in cli.py, which loads a command's modules when it runs)
or one under ``if TYPE_CHECKING:`` is an edge like any other, so neither can hide a cycle.
"""

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parent.parent / "zformation"
CONFIG_PIECES = {
    "zformation.config",
    "zformation.errors",
    "zformation.control.formation",
    "zformation.control.geometry",
    "zformation.control.laws",
    "zformation.control.sigma",
    "zformation.net.endpoints",
    "zformation.net.links",
    "zformation.net.units",
}
LAYERS = {  # top-level name under zformation -> layer; higher layers import lower ones
    "cli": 3, "__main__": 3,
    "nodes": 2, "sim": 2, "analysis": 2, "viz": 2,
    "net": 1, "ros2": 1, "control": 1, "runlog": 1,
}
LAZY_IMPORTS_ALLOWED = {"zformation.cli"}


def _module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _modules() -> dict[str, ast.Module]:
    return {_module_name(p): ast.parse(p.read_text(encoding="utf-8"), str(p))
            for p in sorted(PACKAGE.rglob("*.py"))}


MODULES = _modules()


def _target(node: ast.Import | ast.ImportFrom) -> list[str]:
    """The zformation modules an import statement loads (``from a import b``: a.b if that
    is a module, else a)."""
    if isinstance(node, ast.Import):
        names = [alias.name for alias in node.names]
    else:
        base = node.module or ""
        names = [f"{base}.{a.name}" if f"{base}.{a.name}" in MODULES else base
                 for a in node.names]
    return [n for n in names if n == "zformation" or n.startswith("zformation.")]


def _imports(tree: ast.Module) -> list[tuple[str, ast.stmt, bool]]:
    """(imported module, statement, at module level) for every zformation import; module
    level includes ``if`` and ``try`` blocks, not function or class bodies."""
    found = []

    def visit(node: ast.AST, top: bool) -> None:
        if isinstance(node, ast.Import | ast.ImportFrom):
            found.extend((name, node, top) for name in _target(node))
        inner = top and not isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef
                                       | ast.ClassDef | ast.Lambda)
        for child in ast.iter_child_nodes(node):
            visit(child, inner)

    visit(tree, True)
    return found


def _layer(module: str) -> int:
    if module in CONFIG_PIECES:
        return 0
    top = module.split(".")[1] if "." in module else ""
    assert top in LAYERS, f"{module}: give its package a layer in tests/test_imports.py"
    return LAYERS[top]


EDGES = sorted({(src, dst) for src, tree in MODULES.items()
                for dst, _, _ in _imports(tree) if dst in MODULES and dst != "zformation"})


@pytest.mark.parametrize(("src", "dst"), EDGES, ids=[f"{s}->{d}" for s, d in EDGES])
def test_no_import_points_upward(src, dst):
    assert _layer(dst) <= _layer(src), f"{src} (layer {_layer(src)}) imports {dst} " \
                                       f"(layer {_layer(dst)})"


def test_config_pieces_import_only_pieces():
    for src, dst in EDGES:
        if src in CONFIG_PIECES:
            assert dst in CONFIG_PIECES, f"{src} imports {dst}, which is not a config piece"


def test_the_graph_has_no_cycle():
    graph: dict[str, set[str]] = {m: set() for m in MODULES}
    for src, dst in EDGES:
        graph[src].add(dst)
    state: dict[str, str] = {}

    def visit(module: str, path: list[str]) -> None:
        state[module] = "open"
        for dst in sorted(graph[module]):
            if state.get(dst) == "open":
                cycle = path[path.index(dst):] + [dst] if dst in path else [module, dst]
                pytest.fail("import cycle: " + " -> ".join(cycle))
            if dst not in state:
                visit(dst, [*path, dst])
        state[module] = "done"

    for module in sorted(graph):
        if module not in state:
            visit(module, [module])


def test_no_hidden_imports():
    """No function-level zformation import outside cli.py, no TYPE_CHECKING-only import."""
    for module, tree in MODULES.items():
        for dst, node, top in _imports(tree):
            assert top or module in LAZY_IMPORTS_ALLOWED, \
                f"{module}:{node.lineno} imports {dst} inside a function"
        for node in ast.walk(tree):
            if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
                pytest.fail(f"{module}:{node.lineno}: an import under TYPE_CHECKING")


def test_the_rule_sees_every_import():
    """The checker itself: it finds the edges this file's docstring promises exist."""
    assert ("zformation.config", "zformation.net.links") in EDGES
    assert ("zformation.cli", "zformation.nodes.launch") in EDGES  # function-level
    assert ("zformation.net.zenoh_session", "zformation.net.endpoints") in EDGES


def test_the_cores_and_the_batch_path_load_no_zenoh(tmp_path):
    """WorldCore, RobotCore and the batch simulation are pure: importing them (and all
    they import) and running both batch paths (the cores on the in-memory bus, and the
    vectorised fleet) loads no Zenoh, so their rules run and are tested without a network."""
    import subprocess
    import sys

    config = Path(__file__).resolve().parent.parent / "configs" / "paper_fig5.toml"
    code = ("import sys, zformation.nodes.world_core, zformation.nodes.robot_core\n"
            "from zformation.config import load_config\n"
            "from zformation.sim.batch import run_batch\n"
            "for local in (False, True):\n"
            f"    run_batch(load_config({str(config)!r}, ['scenario.duration=0.5']),\n"
            f"              {str(tmp_path / 'run.mcap')!r}, local=local)\n"
            "print(sorted(m for m in sys.modules if 'zenoh' in m))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout
    assert out.strip() == "[]"
