"""Side effects stay at the edges: the core modules (numeric kernels, flight, tuning, sweeps,
the mission) import no I/O, plotting or progress-bar module, print nothing, open no file and import
nothing inside a function. Files are read and written by io.py (and world.load_map reads the map it
parses); printing and progress bars belong to the CLI and the experiments.

The checker reads each module's syntax tree; a second test injects each kind of violation into a
copy of a core module and checks that the checker catches it.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parent.parent / "p2a_jax"
CORE = [
    "world", "geometry", "rrt_star", "shorten", "planning", "spline", "quadrotor", "control",
    "numerics", "presets", "rollout", "sweep", "recovery", "mission", "time_allocation", "robust",
    "broadphase", "distributed", "corridor", "approach", "flown_timing",
]  # fmt: skip
CORE_FILES = [PACKAGE / f"{name}.py" for name in CORE] + sorted((PACKAGE / "tuning").glob("*.py"))
#: Modules a core module may not import.
FORBIDDEN_MODULES = ("p2a_jax.io", "p2a_jax.plotting", "p2a_jax.blender", "p2a_jax.cli",
                     "matplotlib", "tqdm")  # fmt: skip
#: Calls that print or touch the file system, by name or as a method / module attribute.
FORBIDDEN_CALLS = {"open", "print", "input"}
FILE_METHODS = {
    "read_text", "write_text", "read_bytes", "write_bytes", "mkdir", "unlink", "rmdir", "touch",
    "rename", "savez", "savez_compressed", "savetxt", "loadtxt", "makedirs", "remove",
}  # fmt: skip
FILE_MODULE_CALLS = {("np", "save"), ("np", "load"), ("json", "dump"), ("json", "load"),
                     ("pickle", "dump"), ("pickle", "load")}  # fmt: skip
FILE_MODULES = ("shutil", "tempfile")
#: The one allowed reader: world.load_map reads the map file it parses.
ALLOWED = {("world", "load_map", "read_bytes")}


def _forbidden_module(name: str) -> bool:
    return any(name == m or name.startswith(m + ".") for m in FORBIDDEN_MODULES + FILE_MODULES)


def violations(source: str, module: str) -> list[str]:
    """Every side effect and hidden dependency in one module's source, as 'module:line: what'."""
    tree = ast.parse(source)
    found = []

    def report(node, what):
        found.append(f"{module}:{node.lineno}: {what}")

    def visit(node, function=None):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            function = node.name
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            if function is not None:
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
            if isinstance(f, ast.Name) and f.id in FORBIDDEN_CALLS:
                report(node, f"calls {f.id}()")
            if isinstance(f, ast.Attribute):
                owner = f.value.id if isinstance(f.value, ast.Name) else None
                allowed = (module, function, f.attr) in ALLOWED
                if (f.attr in FILE_METHODS or f.attr == "open") and not allowed:
                    report(node, f"calls .{f.attr}() (file access belongs in io.py)")
                if (owner, f.attr) in FILE_MODULE_CALLS:
                    report(node, f"calls {owner}.{f.attr}() (file access belongs in io.py)")
        for child in ast.iter_child_nodes(node):
            visit(child, function)

    visit(tree)
    return found


def _name(path: Path) -> str:
    return path.stem if path.parent == PACKAGE else f"tuning.{path.stem}"


@pytest.mark.parametrize("path", CORE_FILES, ids=_name)
def test_core_modules_have_no_side_effects(path):
    assert path.is_file(), path
    assert violations(path.read_text(), _name(path)) == []


INJECTIONS = {
    "import tqdm": "import tqdm\n",
    "from p2a_jax import io": "from p2a_jax import io\n",
    "from p2a_jax.plotting import x": "from p2a_jax.plotting import plot_tree\n",
    "import matplotlib.pyplot": "import matplotlib.pyplot as plt\n",
    "print": "def shout():\n    print('hello')\n",
    "open": "def read(p):\n    return open(p).read()\n",
    "write_text": "def save(p):\n    p.write_text('x')\n",
    "np.save": "def save(a):\n    np.save('a.npy', a)\n",
    "shutil": "import shutil\n",
    "lazy import": "def later():\n    import json\n    return json\n",
}


@pytest.mark.parametrize("kind", list(INJECTIONS))
def test_the_checker_catches_each_kind_of_violation(tmp_path, kind):
    source = (PACKAGE / "rollout.py").read_text()
    copy = tmp_path / "rollout.py"
    copy.write_text(source + "\n\n" + INJECTIONS[kind])
    assert violations(source, "rollout") == []
    found = violations(copy.read_text(), "rollout")
    assert len(found) >= 1, kind
    line = int(found[0].split(":")[1])
    assert line > len(source.splitlines()), found  # it points at the injected code


def test_world_load_map_is_the_one_allowed_reader():
    source = (PACKAGE / "world.py").read_text()
    assert "read_bytes" in source and violations(source, "world") == []
    moved = source.replace("def load_map(", "def read_any(")
    assert any("read_bytes" in v for v in violations(moved, "world"))
