"""The project's import rule, checked with `ast` on every module of the package.

Folders are layers. Each package under zformation/ (and each top-level module: errors.py,
runlog.py, cli.py, __main__.py) has a layer in ``LAYERS``, and a module may import a module
of its own package or of a package in a lower layer, never of its own layer or a higher
one; so no two packages import each other and the package graph has no cycle. Within a
package any import is allowed as long as the module graph has no cycle either. Every import
counts: a function-level import (allowed only in cli.py, which loads a command's modules
when it runs) or one under ``if TYPE_CHECKING:`` is an edge like any other, so neither can
hide a cycle. No module imports another module's private names.
"""

import ast
from collections.abc import Iterable
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parent.parent / "zformation"
LAYERS = {  # package (or top-level module) under zformation -> layer, as the README draws it
    "errors": 0,  # the errors the command line reports in one line
    "control": 1,  # pure numpy: the laws, σ-norms, kinematics, geometry, templates, pairs
    "config": 2,  # the scenario config and the pieces it is built from (schema, units, ...)
    "agent": 3,  # one robot's decisions on a Config: its control step, its planner
    "net": 4,  # the wire: keys, messages, link impairments, receiving, the Zenoh session
    "runlog": 5,  # the MCAP run log
    "analysis": 6, "ros2": 6,  # metrics and plots of a run log; ROS 2 over rmw_zenoh
    "viz": 7,  # the viewer channels (they plot what the metrics judge)
    "physics": 8,  # the simulated world: truth, physics, sensing, collisions, lidar
    "cores": 9,  # the world and the robot as pure state machines
    "sim": 10,  # the batch simulation (the cores on a memory bus, or vectorised), sweeps
    "nodes": 11,  # the processes: the cores' Zenoh shells, recorder, view, launch
    "cli": 12,  # the command line
    "__main__": 13,  # python -m zformation
}
LAZY_IMPORTS_ALLOWED = {"zformation.cli"}
# The one named place of a lazy import of an optional heavy dependency: the planner loads
# its geometry (shapely) with its first plan, so that a robot without a planner never does.
HEAVY_LAZY = {("zformation.agent.planner", "zformation.agent.paths")}


def _module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _modules() -> dict[str, ast.Module]:
    return {_module_name(p): ast.parse(p.read_text(encoding="utf-8"), str(p))
            for p in sorted(PACKAGE.rglob("*.py"))}


MODULES = _modules()


def _package(module: str) -> str:
    """The package (or top-level module) under zformation that `module` belongs to."""
    return module.split(".")[1] if "." in module else ""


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


EDGES = sorted({(src, dst) for src, tree in MODULES.items()
                for dst, _, _ in _imports(tree) if dst in MODULES and dst != "zformation"})
PACKAGE_EDGES: dict[tuple[str, str], list[str]] = {}  # (src, dst) package -> module edges
for _src, _dst in EDGES:
    if _package(_src) != _package(_dst):
        PACKAGE_EDGES.setdefault((_package(_src), _package(_dst)), []).append(
            f"{_src} -> {_dst}")


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """A cycle of the directed graph, as the nodes along it, or None."""
    state: dict[str, str] = {}

    def visit(node: str, path: list[str]) -> list[str] | None:
        state[node] = "open"
        for dst in sorted(graph[node]):
            if state.get(dst) == "open":
                return path[path.index(dst):] + [dst]
            if dst not in state and (found := visit(dst, [*path, dst])):
                return found
        state[node] = "done"
        return None

    for node in sorted(graph):
        if node not in state and (found := visit(node, [node])):
            return found
    return None


def test_every_package_has_a_layer():
    packages = {_package(m) for m in MODULES} - {""}
    assert packages <= set(LAYERS), \
        f"give {sorted(packages - set(LAYERS))} a layer in tests/test_imports.py"


@pytest.mark.parametrize(("src", "dst"), sorted(PACKAGE_EDGES),
                         ids=[f"{s}->{d}" for s, d in sorted(PACKAGE_EDGES)])
def test_a_package_imports_only_lower_layers(src, dst):
    assert LAYERS[dst] < LAYERS[src], (
        f"{src} (layer {LAYERS[src]}) imports {dst} (layer {LAYERS[dst]}): "
        + ", ".join(PACKAGE_EDGES[src, dst]))


def _assert_no_cycle(nodes: Iterable[str], edges: Iterable[tuple[str, str]], what: str) -> None:
    graph: dict[str, set[str]] = {n: set() for n in nodes}
    for src, dst in edges:
        graph[src].add(dst)
    cycle = _cycle(graph)
    assert cycle is None, f"{what} cycle: " + " -> ".join(cycle or [])


def test_no_two_packages_import_each_other():
    _assert_no_cycle(LAYERS, PACKAGE_EDGES, "package")


def test_the_module_graph_has_no_cycle():
    _assert_no_cycle(MODULES, EDGES, "import")


def test_no_hidden_imports():
    """No function-level zformation import outside cli.py, no TYPE_CHECKING-only import."""
    for module, tree in MODULES.items():
        for dst, node, top in _imports(tree):
            assert top or module in LAZY_IMPORTS_ALLOWED or (module, dst) in HEAVY_LAZY, \
                f"{module}:{node.lineno} imports {dst} inside a function"
        for node in ast.walk(tree):
            if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
                pytest.fail(f"{module}:{node.lineno}: an import under TYPE_CHECKING")


def _private_uses(tree: ast.Module) -> list[tuple[int, str]]:
    """(line, name) of every private name (``_x``, not ``__x__``) this module takes from
    another zformation module: imported from it, or read off it as an attribute."""
    found, aliases = [], set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("zformation"):
            for a in node.names:
                if f"{node.module}.{a.name}" in MODULES:
                    aliases.add(a.asname or a.name)
                elif a.name.startswith("_") and not a.name.endswith("__"):
                    found.append((node.lineno, f"{node.module}.{a.name}"))
        elif isinstance(node, ast.Import):
            aliases.update(a.asname for a in node.names
                           if a.asname and a.name.startswith("zformation."))
    for node in ast.walk(tree):
        if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name)
                and node.value.id in aliases and node.attr.startswith("_")
                and not node.attr.endswith("__")):
            found.append((node.lineno, f"{node.value.id}.{node.attr}"))
    return found


def test_no_module_takes_another_ones_private_names():
    taken = [f"{module}:{line} {name}" for module, tree in MODULES.items()
             for line, name in _private_uses(tree)]
    assert not taken, taken


def test_the_rule_sees_every_import():
    """The checker itself: it finds the edges this file's docstring promises exist, and the
    private-name check finds both ways of taking one."""
    assert ("zformation.config", "zformation.config.links") in EDGES
    assert ("zformation.cli", "zformation.nodes.launch") in EDGES  # function-level
    assert ("zformation.net.zenoh_session", "zformation.config.endpoints") in EDGES
    assert ("nodes", "net") in PACKAGE_EDGES and ("net", "config") in PACKAGE_EDGES
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    taken = ast.parse("from zformation.net.messages import _vec2\n"
                      "from zformation.net import keys\nkeys._private\n")
    assert [name for _, name in _private_uses(taken)] == [
        "zformation.net.messages._vec2", "keys._private"]


def test_the_cores_and_the_batch_path_load_no_zenoh(tmp_path):
    """WorldCore, RobotCore and the batch simulation are pure: importing them (and all
    they import) and running both batch paths (the cores on the in-memory bus, and the
    vectorised fleet) loads no Zenoh, so their rules run and are tested without a network."""
    import subprocess
    import sys

    config = Path(__file__).resolve().parent.parent / "configs" / "paper_fig5.toml"
    code = ("import sys, zformation.cores.world_core, zformation.cores.robot_core\n"
            "from zformation.config import load_config\n"
            "from zformation.sim.batch import run_batch\n"
            "for local in (False, True):\n"
            f"    run_batch(load_config({str(config)!r}, ['scenario.duration=0.5']),\n"
            f"              {str(tmp_path / 'run.mcap')!r}, local=local)\n"
            "print(sorted(m for m in sys.modules if 'zenoh' in m))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout
    assert out.strip() == "[]"


@pytest.mark.parametrize(("module", "planner", "heavy"), [
    ("zformation.nodes.robot", "none", False), ("zformation.nodes.world", "none", False),
    ("zformation.nodes.recorder", "none", False), ("zformation.nodes.robot", "path", True)])
def test_processes_load_heavy_dependencies_only_when_they_use_them(module, planner, heavy):
    """shapely (the planner's geometry) loads with the first plan, matplotlib only to draw:
    a robot, world or recorder of a fleet without a planner loads neither."""
    import subprocess
    import sys

    config = Path(__file__).resolve().parent.parent / "configs" / (
        "planner_fig5.toml" if planner == "path" else "paper_fig5.toml")
    code = (f"import sys, {module}; from zformation.config import load_config; "
            f"from zformation.agent.robot import RobotController; "
            f"RobotController(0, load_config({str(config)!r})); "
            "print(sorted({m.split('.')[0] for m in sys.modules} & {'shapely', 'matplotlib'}))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.strip()
    assert out == ("['shapely']" if heavy else "[]"), out


def test_a_robot_with_perfect_links_never_loads_numpy_random():
    """numpy.random costs a process about 7 MiB: a robot makes its links' Generators on
    their first draw, so with perfect links it never loads it."""
    import subprocess
    import sys

    config = Path(__file__).resolve().parent.parent / "configs" / "paper_fig5.toml"
    code = ("import sys, zformation.nodes.robot; from zformation.config import load_config; "
            "from zformation.cores.robot_core import RobotCore; "
            f"RobotCore(load_config({str(config)!r}), 0); print('numpy.random' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.strip()
    assert out == "False", out
