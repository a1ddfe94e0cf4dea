"""The package's layout holds: imports run one way through the stages, there is no import cycle
(type-only imports included), and side effects stay at the edges.

    errors, numerics, runtime  <-  world  <-  planning  <-  trajectory  <-  flight  <-  tuning
        <-  mission  <-  parallel, output  <-  cli

A subpackage may import its own modules and any layer below it, never one above or beside it.
The core (everything but output/ and cli/) imports no I/O, plotting or progress-bar module,
prints nothing, opens no file and imports nothing inside a function; files are read and written
by output/ (and world.maptext.read_map_text reads a map file, runtime.trace_cache keeps its
compiled programs on disk).

The checkers read each module's syntax tree; further tests inject each kind of violation into a
copy of a module and check that the checker catches it.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parent.parent / "p2a_jax"
#: Each top-level unit's layer: a unit imports only units of lower layers (and itself).
LAYERS = {
    "errors": 0,
    "numerics": 0,
    "runtime": 1,
    "world": 2,
    "planning": 3,
    "trajectory": 4,
    "flight": 5,
    "tuning": 6,
    "mission": 7,
    "parallel": 8,
    "output": 8,
    "cli": 9,
}
#: The public front door re-exports from every stage.
FACADES = {"p2a_jax", "p2a_jax.__main__"}
EDGES = {"output", "cli"}
#: Modules a core module may not import.
FORBIDDEN_MODULES = ("p2a_jax.output", "p2a_jax.cli", "matplotlib", "tqdm")
#: Calls that print or touch the file system, by name or as a method / module attribute.
FORBIDDEN_CALLS = {"open", "print", "input"}
FILE_METHODS = {
    "read_text",
    "write_text",
    "read_bytes",
    "write_bytes",
    "mkdir",
    "unlink",
    "rmdir",
    "touch",
    "rename",
    "savez",
    "savez_compressed",
    "savetxt",
    "loadtxt",
    "makedirs",
    "remove",
}
FILE_MODULE_CALLS = {
    ("np", "save"),
    ("np", "load"),
    ("json", "dump"),
    ("json", "load"),
    ("pickle", "dump"),
    ("pickle", "load"),
}
FILE_MODULES = ("shutil", "tempfile")
#: The functions (None: all) of a core module that may touch files: the map reader, the compile
#: caches that keep their programs on disk (and the pruning of their folder), and the memory probe
#: that reads /proc and the cgroup.
FILE_ALLOWED = {
    "world.maptext": {"read_map_text"},
    "runtime.trace_cache": None,
    "runtime.executables": None,
    "runtime.cache_size": {"touch", "prune"},
    "runtime.resources": {"available_bytes"},
}
#: Functions that import inside: the device set-up imports JAX only once XLA's flags are set, and
#: the map reader numpy only where it builds arrays (`p2a maps` lists maps without numpy).
LAZY_IMPORT_ALLOWED = {
    "runtime.devices": {"use_all_cores", "make_mesh"},
    "world.maptext": {"_parse_clean", "_parse_checked"},
}


def module_name(path: Path) -> str:
    """'p2a_jax.world.model' for p2a_jax/world/model.py ('p2a_jax.world' for its __init__)."""
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def unit(module: str) -> str:
    """The top-level unit a module belongs to: 'world' for p2a_jax.world.model."""
    return module.split(".")[1] if module.count(".") >= 1 else module


def package_modules() -> dict[str, Path]:
    return {module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def imported(source: str, module: str, is_package: bool) -> list[tuple[int, str]]:
    """Every p2a_jax name `source` imports, type-only imports included, as (line, dotted name):
    `from p2a_jax.world import geometry` gives p2a_jax.world.geometry, `from p2a_jax.world.model
    import World` gives p2a_jax.world.model.World."""
    found = []
    base = module.split(".") if is_package else module.split(".")[:-1]
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                prefix = ".".join(base[: len(base) - node.level + 1])
                target = f"{prefix}.{node.module}" if node.module else prefix
            else:
                target = node.module or ""
            found += [(node.lineno, f"{target}.{a.name}") for a in node.names]
    return [(line, name) for line, name in found if name.split(".")[0] == "p2a_jax"]


def resolve(name: str, modules) -> str | None:
    """The package module an imported name is taken from: the name itself when it is a module,
    else the module that defines it."""
    while name and name not in modules:
        name = name.rpartition(".")[0]
    return name or None


def direction_violations(source: str, module: str, is_package: bool = False) -> list[str]:
    """Imports of `module` that reach a layer above or beside its own, as 'module:line: what'."""
    if module in FACADES:
        return []
    own = unit(module)
    found = []
    for line, name in imported(source, module, is_package):
        other = unit(name)
        if other == own or other not in LAYERS or name == "p2a_jax":
            continue
        if LAYERS[other] >= LAYERS[own]:
            found.append(f"{module}:{line}: imports {name} ({other} is not below {own})")
    return found


def import_graph() -> dict[str, set[str]]:
    modules = package_modules()
    graph = {}
    for name, path in modules.items():
        targets = imported(path.read_text(), name, path.name == "__init__.py")
        graph[name] = {t for _, n in targets if (t := resolve(n, modules)) and t != name}
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle of the graph (its modules in order, the first repeated), or None."""
    state: dict[str, int] = {}  # 1: on the stack, 2: done
    stack: list[str] = []

    def visit(node):
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return stack[stack.index(nxt) :] + [nxt]
            if nxt not in state and (cycle := visit(nxt)):
                return cycle
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (cycle := visit(node)):
            return cycle
    return None


def _forbidden_module(name: str) -> bool:
    return any(name == m or name.startswith(m + ".") for m in FORBIDDEN_MODULES + FILE_MODULES)


def side_effects(source: str, module: str) -> list[str]:
    """Every side effect and hidden dependency in one core module's source, as 'module:line: what'.
    `module` is the name below p2a_jax ('world.model')."""
    tree = ast.parse(source)
    allowed = FILE_ALLOWED.get(module, set())
    lazy = LAZY_IMPORT_ALLOWED.get(module, set())
    found = []

    def report(node, what):
        found.append(f"{module}:{node.lineno}: {what}")

    def visit(node, function=None):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            function = node.name
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            if function is not None and function not in lazy:
                report(node, f"import inside {function}() (imports belong at the top)")
            names = (
                [a.name for a in node.names]
                if isinstance(node, ast.Import)
                else [node.module or ""]
                + [f"{node.module}.{a.name}" for a in node.names if node.module]
            )
            for name in names:
                if _forbidden_module(name):
                    report(node, f"imports {name}")
        if isinstance(node, ast.Call):
            f = node.func
            ok = allowed is None or function in allowed
            if isinstance(f, ast.Name) and f.id in FORBIDDEN_CALLS and not (f.id == "open" and ok):
                report(node, f"calls {f.id}()")
            if isinstance(f, ast.Attribute):
                owner = f.value.id if isinstance(f.value, ast.Name) else None
                if (f.attr in FILE_METHODS or f.attr == "open") and not ok:
                    report(node, f"calls .{f.attr}() (file access belongs in output/)")
                if (owner, f.attr) in FILE_MODULE_CALLS and not ok:
                    report(node, f"calls {owner}.{f.attr}() (file access belongs in output/)")
        for child in ast.iter_child_nodes(node):
            visit(child, function)

    visit(tree)
    return found


MODULES = package_modules()
CORE = {n: p for n, p in MODULES.items() if n not in FACADES and unit(n) not in EDGES}


def test_every_module_belongs_to_a_known_layer():
    stray = [n for n in MODULES if n not in FACADES and unit(n) not in LAYERS]
    assert stray == [], f"modules outside the layers: {stray}"
    top = [p.name for p in PACKAGE.glob("*.py") if p.name not in ("__init__.py", "__main__.py")]
    assert len(top) <= 4, top


@pytest.mark.parametrize("name", sorted(MODULES), ids=str)
def test_imports_run_one_way(name):
    path = MODULES[name]
    assert direction_violations(path.read_text(), name, path.name == "__init__.py") == []


def test_no_import_cycle_not_even_type_only():
    assert find_cycle(import_graph()) is None


def test_flight_never_imports_tuning():
    for name, path in MODULES.items():
        if unit(name) == "flight":
            targets = [n for _, n in imported(path.read_text(), name, path.name == "__init__.py")]
            assert not any(unit(t) == "tuning" for t in targets), name


@pytest.mark.parametrize("name", sorted(CORE), ids=str)
def test_core_modules_have_no_side_effects(name):
    assert side_effects(CORE[name].read_text(), name.removeprefix("p2a_jax.")) == []


SIDE_EFFECTS = {
    "import tqdm": "import tqdm\n",
    "from p2a_jax.output import io": "from p2a_jax.output import io\n",
    "from p2a_jax.output.plotting import x": "from p2a_jax.output.plotting import plot_tree\n",
    "import matplotlib.pyplot": "import matplotlib.pyplot as plt\n",
    "print": "def shout():\n    print('hello')\n",
    "open": "def read(p):\n    return open(p).read()\n",
    "write_text": "def save(p):\n    p.write_text('x')\n",
    "np.save": "def save(a):\n    np.save('a.npy', a)\n",
    "shutil": "import shutil\n",
    "lazy import": "def later():\n    import json\n    return json\n",
}


def _injected_line(found, source):
    assert len(found) >= 1
    return int(found[0].split(":")[1]) > len(source.splitlines())


@pytest.mark.parametrize("kind", list(SIDE_EFFECTS))
def test_the_side_effect_checker_catches_each_kind(kind):
    source = MODULES["p2a_jax.flight.rollout"].read_text()
    assert side_effects(source, "flight.rollout") == []
    found = side_effects(source + "\n\n" + SIDE_EFFECTS[kind], "flight.rollout")
    assert _injected_line(found, source), found  # it points at the injected code


def test_allowances_name_their_functions():
    source = MODULES["p2a_jax.runtime.resources"].read_text()
    assert side_effects(source, "runtime.resources") == []
    assert side_effects(
        source + "\n\ndef peek(p):\n    return open(p).read()\n", "runtime.resources"
    )
    devices = MODULES["p2a_jax.runtime.devices"].read_text()
    assert side_effects(devices, "runtime.devices") == []
    assert side_effects(devices + "\n\ndef later():\n    import jax\n", "runtime.devices")


def test_only_read_map_text_reads_files_in_the_map_parser():
    source = MODULES["p2a_jax.world.maptext"].read_text()
    assert "read_bytes" in source and side_effects(source, "world.maptext") == []
    moved = source.replace("def read_map_text(", "def read_any(")
    assert any("read_bytes" in v for v in side_effects(moved, "world.maptext"))
    assert side_effects(MODULES["p2a_jax.world.mapfile"].read_text(), "world.mapfile") == []


UPWARD = {
    "an upper stage": ("p2a_jax.world.geometry", "from p2a_jax.planning import rrt_star\n"),
    "a sibling edge": ("p2a_jax.parallel.sweep", "from p2a_jax.output import io\n"),
    "type-only": (
        "p2a_jax.flight.rollout",
        "from typing import TYPE_CHECKING\n"
        "if TYPE_CHECKING:\n    from p2a_jax.tuning import flight\n",
    ),
    "relative": ("p2a_jax.trajectory.spline", "from ..mission import pipeline\n"),
}


@pytest.mark.parametrize("kind", list(UPWARD))
def test_the_direction_checker_catches_each_kind(kind):
    name, injected = UPWARD[kind]
    source = MODULES[name].read_text()
    assert direction_violations(source, name) == []
    found = direction_violations(source + "\n" + injected, name)
    assert _injected_line(found, source), found


def test_the_cycle_finder_finds_a_cycle_and_only_a_cycle():
    graph = import_graph()
    assert find_cycle(graph) is None
    # a type-only import back from the broad phase's Grid to the World would close a loop
    looped = {
        **graph,
        "p2a_jax.world.model": graph["p2a_jax.world.model"] | {"p2a_jax.world.broadphase"},
    }
    cycle = find_cycle(looped)
    assert cycle is not None and cycle[0] == cycle[-1]
    assert {"p2a_jax.world.model", "p2a_jax.world.broadphase"} <= set(cycle)
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": set()}) is None
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
