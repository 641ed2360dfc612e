"""The import graph of roverd/ holds the layers: no cycles, no reading of another module's private names.

Read from the source with ast (nothing is imported), so a violation names the file and line. Imports are
counted wherever they stand: at module level, under `if TYPE_CHECKING:` (a cycle hidden from the interpreter
is still one for the reader) and inside functions (a deferred import is still a dependency). Imports of a
package's own `__init__` are not edges: `from roverd.core import ekf` depends on roverd.core.ekf only.
"""

from __future__ import annotations

import ast
import re
from collections.abc import Iterator
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = ROOT / "roverd"


@dataclass(frozen=True)
class Edge:
    """`importer` imports `imported` at `line`."""

    importer: str
    imported: str
    line: int


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


@cache
def _modules() -> dict[str, Path]:
    return {_module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


@cache
def _tree(name: str) -> ast.Module:
    path = _modules()[name]
    return ast.parse(path.read_text(), filename=str(path))


def _is_package(name: str) -> bool:
    return _modules()[name].name == "__init__.py"


def _targets(name: str, node: ast.Import | ast.ImportFrom) -> Iterator[str]:
    """The roverd modules (not packages) an import statement in module `name` loads."""
    modules = _modules()
    if isinstance(node, ast.Import):
        for alias in node.names:
            if alias.name in modules and not _is_package(alias.name):
                yield alias.name
        return
    base = node.module or ""
    if node.level:
        here = name.split(".") if _is_package(name) else name.split(".")[:-1]
        here = here[: len(here) - (node.level - 1)]
        base = ".".join([*here, base] if base else here)
    for alias in node.names:
        sub = f"{base}.{alias.name}"
        if sub in modules and not _is_package(sub):
            yield sub
        elif base in modules and not _is_package(base):
            yield base


@cache
def _edges() -> tuple[Edge, ...]:
    out: list[Edge] = []
    for name in _modules():
        for node in ast.walk(_tree(name)):
            if isinstance(node, ast.Import | ast.ImportFrom):
                out.extend(Edge(name, t, node.lineno) for t in _targets(name, node) if t != name)
    return tuple(out)


def _graph() -> dict[str, set[str]]:
    graph: dict[str, set[str]] = {n: set() for n in _modules()}
    for e in _edges():
        graph[e.importer].add(e.imported)
    return graph


def _cycles() -> list[list[str]]:
    """One cycle per strongly connected component of more than one module (Tarjan), as a readable path."""
    graph = _graph()
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    components: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                components.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return [_path_through(graph, c) for c in components]


def _path_through(graph: dict[str, set[str]], component: list[str]) -> list[str]:
    """A shortest cycle from the component's first module back to itself."""
    start, members = component[0], set(component)
    previous: dict[str, str] = {}
    frontier = [start]
    while frontier:
        nxt = []
        for v in frontier:
            for w in sorted(graph[v] & members):
                if w == start:
                    path = [v]
                    while path[-1] != start:
                        path.append(previous[path[-1]])
                    return [start, *reversed(path[:-1]), start] if len(path) > 1 else [start, v, start]
                if w not in previous:
                    previous[w] = v
                    nxt.append(w)
        frontier = nxt
    return component


def _reaches(start: str, target: str) -> list[str] | None:
    """An import chain from start to target, or None."""
    graph = _graph()
    previous: dict[str, str] = {}
    frontier, seen = [start], {start}
    while frontier:
        nxt = []
        for v in frontier:
            for w in sorted(graph[v]):
                if w in seen:
                    continue
                previous[w] = v
                if w == target:
                    chain = [w]
                    while chain[-1] != start:
                        chain.append(previous[chain[-1]])
                    return chain[::-1]
                seen.add(w)
                nxt.append(w)
        frontier = nxt
    return None


def _forbidden(layer: str, banned: tuple[str, ...]) -> list[str]:
    def under(name: str, prefix: str) -> bool:
        return name == prefix or name.startswith(prefix + ".")

    return sorted({f"{_modules()[e.importer].relative_to(ROOT)}:{e.line} imports {e.imported}" for e in _edges()
                   if under(e.importer, layer) and any(under(e.imported, b) for b in banned)})


def _own_private_names(tree: ast.Module) -> set[str]:
    """Private names a module defines: functions, classes, assignments, attributes set on any object."""
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
            names.add(node.name)
        elif isinstance(node, ast.Name) and isinstance(node.ctx, ast.Store):
            names.add(node.id)
        elif isinstance(node, ast.Attribute) and isinstance(node.ctx, ast.Store):
            names.add(node.attr)  # set here, on whatever object: this module's own name
        elif isinstance(node, ast.arg):
            names.add(node.arg)
        elif isinstance(node, ast.alias):
            names.add((node.asname or node.name).split(".")[0])
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            names.add(node.target.id)
    return {n for n in names if n.startswith("_")}


# namedtuple's public API starts with an underscore so as not to clash with field names
NAMEDTUPLE_API = frozenset({"_replace", "_asdict", "_fields", "_make", "_field_defaults"})


def _annotations(tree: ast.Module) -> set[int]:
    """ids of the nodes inside annotations (types are not reads: every module has `from __future__ import`)."""
    inside: set[int] = set()
    for node in ast.walk(tree):
        notes: list[ast.expr | None] = []
        if isinstance(node, ast.arg | ast.AnnAssign):
            notes.append(node.annotation)
        elif isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            notes.append(node.returns)
        for note in notes:
            if note is not None:
                inside.update(id(n) for n in ast.walk(note))
    return inside


def _foreign(attr: str, own: set[str]) -> bool:
    if attr == "__self__":  # a bound method's object: reaching into what a callable was built from
        return True
    dunder = attr.startswith("__") and attr.endswith("__")
    return attr.startswith("_") and not dunder and attr not in own and attr not in NAMEDTUPLE_API


def _private_reads() -> list[str]:
    """`obj._name` where the module never sets _name itself (also through getattr), `from m import _name`."""
    found: list[str] = []
    for name, path in _modules().items():
        tree = _tree(name)
        own = _own_private_names(tree)
        skip = _annotations(tree)
        where = path.relative_to(ROOT)
        for node in ast.walk(tree):
            if id(node) in skip:
                continue
            if isinstance(node, ast.Attribute) and _foreign(node.attr, own):
                found.append(f"{where}:{node.lineno} reads {ast.unparse(node)}")
            elif (isinstance(node, ast.Call) and isinstance(node.func, ast.Name)
                  and node.func.id in ("getattr", "setattr", "hasattr") and len(node.args) >= 2
                  and isinstance(arg := node.args[1], ast.Constant) and isinstance(arg.value, str)
                  and _foreign(arg.value, own)):
                found.append(f"{where}:{node.lineno} reads {ast.unparse(node)}")
            elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("roverd"):
                found.extend(f"{where}:{node.lineno} imports {node.module}.{a.name}" for a in node.names
                             if a.name.startswith("_") and not a.name.startswith("__"))
    return found


def test_the_analysis_sees_the_imports_it_must() -> None:
    # the analysis itself: a known edge, a relative import, a TYPE_CHECKING import
    edges = {(e.importer, e.imported) for e in _edges()}
    assert ("roverd.app", "roverd.wiring") in edges
    assert ("roverd.core.ekf2d", "roverd.core.ekf") in edges
    assert ("roverd.core.ekf", "roverd.core.measurement") in edges  # under TYPE_CHECKING
    assert _path_through({"a": {"b"}, "b": {"c"}, "c": {"a"}}, ["a", "b", "c"]) == ["a", "b", "c", "a"]


def test_no_import_cycle() -> None:
    cycles = _cycles()
    assert not cycles, "import cycles:\n" + "\n".join(" -> ".join(c) for c in cycles)


def test_core_imports_nothing_above_it() -> None:
    banned = ("roverd.bus", "roverd.topics", "roverd.messages", "roverd.nodes", "roverd.links", "roverd.api",
              "roverd.sim", "roverd.record", "roverd.app", "roverd.wiring", "roverd.config")
    assert not (bad := _forbidden("roverd.core", banned)), "\n".join(bad)


def test_nodes_import_nothing_of_record() -> None:
    assert not (bad := _forbidden("roverd.nodes", ("roverd.record",))), "\n".join(bad)


@pytest.mark.parametrize("tool", ["roverd.sim.service", "roverd.sim.headless", "roverd.replay", "roverd.calibrate"])
def test_sim_and_tools_never_import_app(tool: str) -> None:
    chain = _reaches(tool, "roverd.app")
    assert chain is None, " -> ".join(chain or [])


def test_every_sim_module_stays_clear_of_app() -> None:
    chains = [c for m in _modules() if m.startswith("roverd.sim") and (c := _reaches(m, "roverd.app"))]
    assert not chains, "\n".join(" -> ".join(c) for c in chains)


def test_no_module_reads_another_modules_private_names() -> None:
    found = _private_reads()
    assert not found, "\n".join(found)


# Modules that read the wall clock on purpose; every other one takes the daemon's `roverd.clock.Clock`, so the
# same wiring runs live and on virtual time.
WALL_CLOCK_READERS = {
    "roverd.clock": "the clock itself",
    "roverd.progress": "redraws a terminal progress bar: real seconds, for the person watching",
    "roverd.doctor": "times real network answers",
    "roverd.hil": "waits for the simavr child process, which runs in real time",
    "roverd.api.http": "rate-limits log lines per client: the journal's size, not the rover's behaviour",
}


def _loop_expr(node: ast.expr) -> bool:
    """`loop`, `self._loop`, `asyncio.get_running_loop()`: what `.time()` would be the event loop's clock of."""
    if isinstance(node, ast.Name):
        return node.id.endswith("loop")
    if isinstance(node, ast.Attribute):
        return node.attr.endswith("loop")
    return (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute | ast.Name)
            and getattr(node.func, "attr", getattr(node.func, "id", "")) in ("get_running_loop", "get_event_loop"))


def _clock_reads(name: str) -> list[str]:
    """`time.monotonic` (called or passed), `from time import monotonic`, `loop.time()` in module `name`."""
    where = _modules()[name].relative_to(ROOT)
    found = []
    for node in ast.walk(_tree(name)):
        if (isinstance(node, ast.Attribute) and node.attr in ("monotonic", "monotonic_ns")
                and isinstance(node.value, ast.Name) and node.value.id == "time"):
            found.append(f"{where}:{node.lineno} reads {ast.unparse(node)}")
        elif isinstance(node, ast.ImportFrom) and node.module == "time":
            found.extend(f"{where}:{node.lineno} imports time.{a.name}" for a in node.names
                         if a.name in ("monotonic", "monotonic_ns"))
        elif (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "time"
              and not node.args and _loop_expr(node.func.value)):
            found.append(f"{where}:{node.lineno} reads {ast.unparse(node)}")
    return found


def test_the_clock_analysis_sees_the_reads_it_must() -> None:
    assert any(r.endswith("reads time.monotonic") for r in _clock_reads("roverd.progress"))  # called
    assert any(r.endswith("reads time.monotonic") for r in _clock_reads("roverd.api.http"))  # a default argument
    tree = ast.parse("import asyncio\nloop = asyncio.get_running_loop()\nloop.time()\n"
                     "asyncio.get_running_loop().time()\nself._loop.time()\nx.time()\n")
    calls = [n for n in ast.walk(tree) if isinstance(n, ast.Call) and isinstance(n.func, ast.Attribute)
             and n.func.attr == "time"]
    assert [_loop_expr(c.func.value) for c in calls if isinstance(c.func, ast.Attribute)] == [True, True, True, False]


def test_only_the_clock_and_the_wall_clock_tools_read_the_monotonic_clock() -> None:
    found = sorted(r for m in _modules() if m not in WALL_CLOCK_READERS for r in _clock_reads(m))
    assert not found, ("read the time from the daemon's Clock (roverd.clock) instead:\n" + "\n".join(found))


# A quaternion's yaw, atan2(2 (w z + x y), 1 - 2 (y^2 + z^2)), with any names and spacing, math or numpy.
_QUAT_YAW = re.compile(r"(?:atan2|arctan2)\(\s*2(?:\.0*)?\s*\*\s*\(\s*\w+\s*\*\s*\w+\s*\+\s*\w+\s*\*\s*\w+\s*\)")


def _python_sources() -> dict[str, str]:
    return {name: path.read_text() for name, path in _modules().items()}


def test_yaw_from_a_quaternion_is_written_once() -> None:
    found = {name for name, text in _python_sources().items() if _QUAT_YAW.search(text)}
    # The pattern sees the one definition (so it would see a copy), and nothing else has one.
    assert found == {"roverd.core.rotations"}, f"quaternion-to-yaw outside core/rotations.py: {sorted(found)}"


def test_the_rebase_on_reset_rule_is_applied_in_one_place() -> None:
    # WheelOdometry.rebase() is called by nodes.odometry.RawOdometry only; the events that call for it are
    # named once, in core.odometry (replay, calibrate and the node all go through RawOdometry).
    callers = {name for name, text in _python_sources().items() if re.search(r"\.rebase\(\)", text)}
    assert callers == {"roverd.nodes.odometry"}, sorted(callers)
    event_lists = {name for name, text in _python_sources().items()
                   if re.search(r"""["']hello["']\s*,\s*["']reset["']""", text)}
    assert event_lists == {"roverd.core.odometry"}, sorted(event_lists)
