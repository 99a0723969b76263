"""The house's import layers, held by reading every import statement of the repository's modules.

Every ``import`` and ``from ... import`` counts, wherever it stands: at module level, inside a
function, under ``if TYPE_CHECKING:``. (Python hides a circle behind the last two; a reader and
a port to another language do not get to.) The modules are those of ``protocol``, ``game``,
``learner``, ``experiment``, ``benchmarks`` and ``launch.py``; tests may import anything.

The rules:

==============  ===============================================================================
room            may import (of this repository)
==============  ===============================================================================
protocol        protocol only; and never torch or pygame (both processes load it)
game            game, protocol; never torch
learner         learner, protocol; never pygame
experiment      experiment, game, learner, protocol
benchmarks      anything but launch
launch.py       anything (the top)
==============  ===============================================================================

Inside ``protocol`` each module imports only modules below it in ``PROTOCOL_LAYERS``, the order
in which a reader of another language would implement the protocol. A package (the
conformance kit, the golden vectors) is one layer: its modules may import one another. Inside
``experiment`` each module imports only its own room and the rooms below it in
``EXPERIMENT_ROOMS`` (design, runs, analysis, report, then the commands at the top): no arrow
back up. And no import circle anywhere, of any length, except those named in ``KNOWN_CIRCLES``.

An import names the module it loads: ``from protocol.codec import encode`` is an edge to
``protocol.codec``; ``from protocol import codec`` is an edge to ``protocol.codec`` as well (a
submodule), ``from protocol import encode`` one to the package ``protocol``. The parent packages
Python runs on the way (``protocol/__init__.py`` before ``protocol.codec``) are not edges: a
package's ``__init__`` that re-exports its modules is not a circle with them.
"""

from __future__ import annotations

import ast
from collections.abc import Collection
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("protocol", "game", "learner", "experiment", "benchmarks")
SCRIPTS = ("launch",)  # top-level modules
OURS = (*PACKAGES, *SCRIPTS, "tests")  # first components that name this repository's modules

ROOMS: dict[str, frozenset[str]] = {
    "protocol": frozenset({"protocol"}),
    "game": frozenset({"game", "protocol"}),
    "learner": frozenset({"learner", "protocol"}),
    "experiment": frozenset({"experiment", "game", "learner", "protocol"}),
    "benchmarks": frozenset(set(OURS) - {"launch"}),
    "launch": frozenset(OURS),
}
"""room -> the rooms its modules may import."""

FORBIDDEN: dict[str, frozenset[str]] = {
    "protocol": frozenset({"torch", "pygame"}),
    "game": frozenset({"torch"}),
    "learner": frozenset({"pygame"}),
}
"""room -> third-party packages it never imports (the game process never loads torch, ...)."""

PROTOCOL_LAYERS = (
    "protocol.schedule",     # the weight schedule of section 6: arithmetic, imports nothing
    "protocol.fields",       # ProtocolError, codes, dtypes, limits; a field's Rule and its check
    "protocol.models",       # the model format: architectures, parameter layout, forward pass
    "protocol.messages",     # every message as a checked dataclass; the kind -> class registry
    "protocol.codec",        # messages <-> msgpack bytes: envelope, arrays, the object scan
    "protocol",              # the package: re-exports the layers above
    "protocol.security",     # who may connect: endpoints, loopback, CURVE keys
    "protocol.monitor",      # connection liveness: refused handshakes, a broken connection
    "protocol.gate",         # the learner's bound on connections not admitted
    "protocol.transport",    # the ZeroMQ sockets
    "protocol.checkpoint",   # network files (safetensors)
    "protocol.progress",     # the live progress line
    "protocol.provenance",   # the machine and kernels a process computes with
    "protocol.vectors",      # golden vectors (a package)
    "protocol.conformance",  # the conformance kit (a package)
)
"""protocol's modules, lowest first: each imports only modules before it."""

EXPERIMENT_ROOMS = (
    "experiment.design",    # the paper's constants, run configs and profiles, spec files, the plan
    "experiment.runs",      # a run's processes, playing episodes, many runs (here or on Ray)
    "experiment.analysis",  # reading runs and deciding what they show (measures, tests, claims)
    "experiment.report",    # the figures, the tables, REPORT.md and metrics.json
    "experiment",           # the top: the commands, the experiment as a whole, the Python API
)
"""experiment's rooms, lowest first: each module imports only its own room and those before it.
A room is a subpackage of ``experiment``; a module directly in ``experiment/`` is of the top."""

KNOWN_CIRCLES: tuple[frozenset[str], ...] = ()
"""Import circles that exist now and are being removed; any other circle fails the test, and
so does an entry here that no longer exists."""


# ------------------------------------------------------------------------------ the walk

def module_name(path: Path, root: Path = ROOT) -> str:
    """``protocol/codec.py`` -> ``protocol.codec``; ``protocol/__init__.py`` -> ``protocol``."""
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def repo_modules(root: Path = ROOT) -> dict[str, Path]:
    """Every module of the rooms (tests excluded): name -> file."""
    files = [root / f"{name}.py" for name in SCRIPTS]
    for package in PACKAGES:
        files += sorted((root / package).rglob("*.py"))
    return {module_name(f, root): f for f in files}


def absolute(node: ast.ImportFrom, module: str, is_package: bool) -> str:
    """The absolute module name a ``from ... import`` statement in ``module`` starts from."""
    if not node.level:
        return node.module or ""
    package = module.split(".") if is_package else module.split(".")[:-1]
    anchor = package[:len(package) - node.level + 1]
    return ".".join([*anchor, *([node.module] if node.module else [])])


def resolve(name: str, known: Collection[str]) -> str | None:
    """The module of ours that importing ``name`` loads (its longest known prefix), or None for a
    module not of this repository (the standard library, numpy, ...)."""
    if name.split(".")[0] not in OURS:
        return None
    parts = name.split(".")
    for end in range(len(parts), 0, -1):
        if ".".join(parts[:end]) in known:
            return ".".join(parts[:end])
    return name  # ours but no module here (tests, or a typo): the room check still sees it


def imports(source: str, module: str, is_package: bool, known: Collection[str]) -> set[str]:
    """The modules of ours that ``source`` (module ``module``) imports, wherever the statement
    stands: ``ast.walk`` visits function bodies and ``if TYPE_CHECKING:`` blocks alike."""
    found: set[str | None] = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found.update(resolve(alias.name, known) for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = absolute(node, module, is_package)
            for alias in node.names:
                sub = f"{base}.{alias.name}"
                found.add(sub if sub in known else resolve(base, known))
    return {name for name in found if name is not None and name != module}


def third_party(source: str) -> set[str]:
    """The top-level names of the absolute imports in ``source`` (``torch``, ``numpy``, ...)."""
    found: set[str] = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and not node.level and node.module:
            found.add(node.module.split(".")[0])
    return found - set(OURS)


def import_graph(root: Path = ROOT) -> dict[str, set[str]]:
    """module -> the modules of ours it imports."""
    modules = repo_modules(root)
    return {name: imports(path.read_text(), name, path.name == "__init__.py", modules)
            for name, path in modules.items()}


def circles(graph: dict[str, set[str]]) -> set[frozenset[str]]:
    """The graph's import circles: its strongly connected components of two or more modules
    (Tarjan's algorithm, iterative; `imports` drops self-imports)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: set[frozenset[str]] = set()
    for start in sorted(graph):
        if start in index:
            continue
        work = [(start, iter(sorted(graph.get(start, ()))))]
        index[start] = low[start] = len(index)
        stack.append(start)
        on_stack.add(start)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = len(index)
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph.get(child, ())))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                component = set()
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    component.add(member)
                    if member == node:
                        break
                if len(component) > 1:
                    found.add(frozenset(component))
    return found


def room(module: str) -> str:
    return module.split(".")[0]


def layer(module: str) -> int | None:
    """The position of a protocol module in PROTOCOL_LAYERS: its own entry, or its package's
    (the package ``protocol`` itself stands for its ``__init__`` only); None if undeclared."""
    for i, name in enumerate(PROTOCOL_LAYERS):
        if module == name or (name != "protocol" and module.startswith(name + ".")):
            return i
    return None


def experiment_room(module: str, modules: Collection[str]) -> str:
    """The room of an ``experiment`` module: ``experiment.runs.run`` -> ``experiment.runs``;
    ``experiment.api`` -> ``experiment`` (the top); a subpackage is a room of its own."""
    parts = module.split(".")
    if len(parts) > 2:
        return ".".join(parts[:2])
    if len(parts) == 2 and any(m.startswith(module + ".") for m in modules):
        return module  # a subpackage's own __init__
    return "experiment"


def experiment_layer(module: str, modules: Collection[str]) -> int | None:
    """The position of an experiment module's room in EXPERIMENT_ROOMS; None if undeclared."""
    name = experiment_room(module, modules)
    return EXPERIMENT_ROOMS.index(name) if name in EXPERIMENT_ROOMS else None


GRAPH = import_graph()


# ------------------------------------------------------------------------------ the walk itself

KNOWN = {"protocol", "protocol.codec", "protocol.fields", "protocol.conformance",
         "protocol.conformance.report", "game", "game.client"}


@pytest.mark.parametrize("module, is_package, source, expected", [
    ("game.client", False, "import numpy as np\nimport protocol.codec", {"protocol.codec"}),
    ("game.client", False, "from protocol.codec import encode, decode", {"protocol.codec"}),
    ("game.client", False, "from protocol import encode", {"protocol"}),
    ("game.client", False, "from protocol import codec, encode", {"protocol.codec", "protocol"}),
    ("game.client", False, "from protocol import codec, fields", {"protocol.codec",
                                                                  "protocol.fields"}),
    ("game.client", False, "def f():\n    from protocol.fields import rule\n",
     {"protocol.fields"}),
    ("game.client", False, "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n"
     "    from protocol.codec import Message\n", {"protocol.codec"}),
    ("game.client", False, "try:\n    import protocol.fields as f\nexcept ImportError:\n"
     "    pass\n", {"protocol.fields"}),
    ("protocol.conformance.report", False, "from . import fields", {"protocol.conformance"}),
    ("protocol.conformance.report", False, "from .. import fields", {"protocol.fields"}),
    ("protocol.conformance", True, "from .report import Check", {"protocol.conformance.report"}),
    ("protocol.conformance", True, "from protocol.conformance.report import Check",
     {"protocol.conformance.report"}),
    ("protocol.codec", False, "from protocol.codec import x\nimport msgpack", set()),
    ("game.client", False, "from tests.test_x import y", {"tests.test_x"}),
])
def test_the_walk_finds_every_import(module, is_package, source, expected):
    assert imports(source, module, is_package, KNOWN) == expected


@pytest.mark.parametrize("graph, expected", [
    ({"a": {"b"}, "b": {"c"}, "c": set()}, set()),
    ({"a": {"b"}, "b": {"a"}}, {frozenset("ab")}),
    ({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}, {frozenset("abc")}),
    ({"a": {"b"}, "b": {"a"}, "c": {"d"}, "d": {"c", "a"}}, {frozenset("ab"), frozenset("cd")}),
    ({"a": {"b", "c"}, "b": {"d"}, "c": {"d"}, "d": set()}, set()),  # a diamond is no circle
])
def test_circles_are_found(graph, expected):
    assert circles(graph) == expected


def test_the_walk_sees_the_repository():
    # Not vacuous: every room is there, and edges of each kind are found.
    assert {room(m) for m in GRAPH} == {*PACKAGES, *SCRIPTS}
    assert "protocol.codec" in GRAPH["protocol.transport"]  # at module level
    assert "protocol.messages" in GRAPH["protocol.vectors"]  # inside functions only
    for side in ("game", "learner"):  # both processes speak the protocol
        assert any(room(t) == "protocol" for m in GRAPH if room(m) == side for t in GRAPH[m])
    # Every room of experiment holds modules, and edges between the rooms are found.
    assert {experiment_room(m, GRAPH) for m in GRAPH if room(m) == "experiment"} == set(
        EXPERIMENT_ROOMS)
    assert "experiment.design.plan" in GRAPH["experiment.runs.execute"]
    assert "experiment.analysis.load" in GRAPH["experiment.report.write"]
    assert "experiment.report.write" in GRAPH["experiment.commands"]  # inside a function


@pytest.mark.parametrize("module, expected", [
    ("experiment.runs.run", "experiment.runs"), ("experiment.runs", "experiment.runs"),
    ("experiment.api", "experiment"), ("experiment", "experiment"),
    ("experiment.design.plan", "experiment.design"),
])
def test_an_experiment_module_is_in_its_subpackages_room(module, expected):
    assert experiment_room(module, GRAPH) == expected


# ------------------------------------------------------------------------------ the rules

def test_each_room_imports_only_the_rooms_below_it():
    wrong = sorted(f"{module} imports {target}" for module, targets in GRAPH.items()
                   for target in targets if room(target) not in ROOMS[room(module)])
    assert not wrong, "\n".join(wrong)


def test_no_room_imports_a_framework_it_must_not_load():
    modules = repo_modules()
    wrong = sorted(f"{name} imports {lib}" for name, path in modules.items()
                   for lib in third_party(path.read_text()) & FORBIDDEN.get(room(name), set()))
    assert not wrong, "\n".join(wrong)


def test_every_protocol_module_has_a_declared_layer():
    undeclared = sorted(m for m in GRAPH if room(m) == "protocol" and layer(m) is None)
    assert not undeclared, f"add {undeclared} to PROTOCOL_LAYERS, where it belongs"
    missing = sorted(name for name in PROTOCOL_LAYERS if name not in GRAPH)
    assert not missing, f"PROTOCOL_LAYERS names modules that do not exist: {missing}"


def test_protocol_modules_import_only_layers_below_them():
    wrong = []
    for module, targets in GRAPH.items():
        if room(module) != "protocol" or layer(module) is None:
            continue
        for target in targets:
            below = layer(target)
            if below is not None and below > layer(module):  # the same layer: one package
                wrong.append(f"{module} (layer {layer(module)}) imports {target} "
                             f"(layer {below})")
    assert not sorted(wrong), "\n".join(sorted(wrong))


def test_every_experiment_module_is_in_a_declared_room():
    undeclared = sorted({experiment_room(m, GRAPH) for m in GRAPH if room(m) == "experiment"
                         and experiment_layer(m, GRAPH) is None})
    assert not undeclared, f"add {undeclared} to EXPERIMENT_ROOMS, where it belongs"


def test_experiment_rooms_import_only_rooms_below_them():
    """No arrow back up: the design knows nothing of runs, a run nothing of its analysis, the
    analysis nothing of the report, and nothing below the top imports a command."""
    wrong = []
    for module, targets in GRAPH.items():
        if room(module) != "experiment" or experiment_layer(module, GRAPH) is None:
            continue
        for target in targets:
            if room(target) != "experiment":
                continue
            below = experiment_layer(target, GRAPH)
            if below is not None and below > experiment_layer(module, GRAPH):
                wrong.append(f"{module} ({experiment_room(module, GRAPH)}) imports {target} "
                             f"({experiment_room(target, GRAPH)})")
    assert not wrong, "\n".join(sorted(wrong))


def test_no_import_circle():
    found = circles(GRAPH)
    new = sorted(sorted(c) for c in found - set(KNOWN_CIRCLES))
    assert not new, f"import circles: {new}"
    gone = sorted(sorted(c) for c in set(KNOWN_CIRCLES) - found)
    assert not gone, f"no longer circles, remove them from KNOWN_CIRCLES: {gone}"
