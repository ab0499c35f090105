"""The layers of the code hold: an ast walk of every import in src/ and services/.

Bottom up: the generated wire code (`d2sr.v1`); the core the services share (`d2sr.core`); the
services (`d2sr.actor`, `d2sr.replay`, `d2sr.learner`), which never import one another; the
library (the package's facade `d2sr`, the Python API `d2sr.api`, evaluation, export, analysis,
episode-log tools, training and experiments, the operator's calls, the router); the commands
(`d2sr.cli`), which parse arguments and call the library. A module imports only its own layer
and those below it, and no two modules import each other, however indirectly.

Every import statement counts: at module level, inside a function (it runs when the function
is called) and under `if TYPE_CHECKING:` (a type still names the module it comes from). Where a
package's `__init__` runs because a submodule is imported, that is not counted as an edge: an
`__init__` that imports its own submodules (`d2sr.experiments`) would otherwise make every
submodule a cycle with it.
"""

from __future__ import annotations

import ast
import tomllib
from collections.abc import Iterator
from dataclasses import dataclass
from functools import cache
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
GENERATED = "d2sr.v1"
COMMANDS = "d2sr.cli"
SERVICES = ("d2sr.actor", "d2sr.replay", "d2sr.learner")
LAYERS = ("wire", "core", "service", "library", "command")
MAX_LINES = 600
COMMANDS_SHARE = 0.25
"""The commands' part of the lines of src/ and services/ (the generated wire code aside)."""

ALLOWED_UPWARD: dict[tuple[str, str], str] = {}
"""Imports that go up a layer and are known: each names why. An entry whose import is gone
fails too, so the list only shrinks."""
ALLOWED_LONG: dict[str, str] = {}
"""Files over MAX_LINES that are known, as ALLOWED_UPWARD."""


@dataclass(frozen=True)
class Import:
    source: str
    """The importing module."""
    target: str
    """The d2sr module imported (a name imported from a module is an import of that module)."""
    line: int

    def __str__(self) -> str:
        return f"{self.source} -> {self.target} (line {self.line})"


def layer(module: str) -> str:
    def within(package: str) -> bool:
        return module == package or module.startswith(package + ".")

    if within(GENERATED):
        return "wire"
    if within("d2sr.core"):
        return "core"
    if any(within(service) for service in SERVICES):
        return "service"
    if within(COMMANDS):
        return "command"
    return "library"


def service_of(module: str) -> str | None:
    return next((s for s in SERVICES if module == s or module.startswith(s + ".")), None)


@cache
def modules() -> dict[str, Path]:
    """Every module of the distribution by its import name, found where pyproject's package-dir
    puts each package."""
    setuptools = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
    found: dict[str, Path] = {}
    for package, folder in setuptools["package-dir"].items():
        for path in sorted((REPO / folder).rglob("*.py")):
            parts = path.relative_to(REPO / folder).with_suffix("").parts
            name = ".".join([package, *(p for p in parts if p != "__init__")])
            found[name] = path
    return found


def _resolve(name: str) -> str | None:
    """The d2sr module `name` is or lies in (None for another distribution's)."""
    if name != "d2sr" and not name.startswith("d2sr."):
        return None
    while name not in modules() and "." in name:
        name = name.rsplit(".", 1)[0]
    return name


def _imports_of(module: str, path: Path) -> Iterator[Import]:
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                head = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*head, *([base] if base else [])])
            # `from a import b`: the module a.b where there is one, else a name of module a.
            names = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules() else base for a in node.names]
        else:
            continue
        for name in names:
            target = _resolve(name)
            if target is not None and target != module:
                yield Import(module, target, node.lineno)


@cache
def imports() -> list[Import]:
    return [i for module, path in modules().items() for i in _imports_of(module, path)]


def _rel(path: Path) -> str:
    return str(path.relative_to(REPO))


def test_the_walk_sees_the_layers_and_their_imports() -> None:
    """Not vacuous: every layer has modules, and imports known to exist are found, a
    function-level one and a type-only one among them."""
    assert {layer(m) for m in modules()} == set(LAYERS)
    found = {(i.source, i.target) for i in imports()}
    assert ("d2sr.cli.main", "d2sr") in found  # inside cli(): the version
    assert ("d2sr.api", "d2sr.evaluation.episodes") in found
    assert ("d2sr.evaluation.policies", "d2sr.actor.policy") in found  # under TYPE_CHECKING
    assert ("d2sr.actor.worker", "d2sr.core.rollout") in found


def test_nothing_outside_the_commands_imports_them() -> None:
    wrong = [i for i in imports() if layer(i.target) == "command" and layer(i.source) != "command"]
    assert not wrong, "\n".join(map(str, wrong))


def test_the_commands_reach_the_services_through_the_library() -> None:
    wrong = [i for i in imports() if layer(i.source) == "command" and layer(i.target) == "service"]
    assert not wrong, "\n".join(map(str, wrong))


def _upward() -> list[Import]:
    rank = {name: i for i, name in enumerate(LAYERS)}
    return [i for i in imports() if rank[layer(i.target)] > rank[layer(i.source)]]


def test_nothing_imports_a_layer_above_its_own() -> None:
    """The core imports no service, library or command; a service no library or command; the
    wire code nothing of d2sr's but itself."""
    wrong = [i for i in _upward() if (i.source, i.target) not in ALLOWED_UPWARD]
    assert not wrong, "\n".join(map(str, wrong))


def test_every_allowed_upward_import_is_still_there() -> None:
    stale = set(ALLOWED_UPWARD) - {(i.source, i.target) for i in _upward()}
    assert not stale, f"gone, so drop them from ALLOWED_UPWARD: {sorted(stale)}"


def test_no_service_imports_another() -> None:
    wrong = [
        i
        for i in imports()
        if layer(i.source) == layer(i.target) == "service" and service_of(i.source) != service_of(i.target)
    ]
    assert not wrong, "\n".join(map(str, wrong))


def _cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan's algorithm)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(edges.get(v, ())):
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
                found.append(sorted(component))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return found


def test_the_cycle_finder_finds_a_cycle() -> None:
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_cycles() -> None:
    edges: dict[str, set[str]] = {}
    for i in imports():
        edges.setdefault(i.source, set()).add(i.target)
    cycles = _cycles(edges)
    lines = [
        " <-> ".join(c) + ": " + "; ".join(str(i) for i in imports() if i.source in c and i.target in c) for c in cycles
    ]
    assert not cycles, "\n".join(lines)


def _lines(path: Path) -> int:
    return len(path.read_text().splitlines())


def _counted() -> list[Path]:
    """The files whose lines count: every module but the generated wire code."""
    return [path for module, path in modules().items() if layer(module) != "wire"]


def test_no_file_is_over_600_lines() -> None:
    long = {_rel(p): _lines(p) for p in _counted() if _lines(p) > MAX_LINES}
    assert {f: n for f, n in long.items() if f not in ALLOWED_LONG} == {}
    stale = set(ALLOWED_LONG) - set(long)
    assert not stale, f"no longer over {MAX_LINES} lines, so drop them from ALLOWED_LONG: {sorted(stale)}"


def test_the_commands_are_at_most_a_quarter_of_the_code() -> None:
    lines = {module: _lines(path) for module, path in modules().items() if layer(module) != "wire"}
    commands = sum(n for module, n in lines.items() if layer(module) == "command")
    assert commands <= COMMANDS_SHARE * sum(lines.values()), f"{commands} of {sum(lines.values())} lines"
