"""What every command's job shares once the numeric code is loaded: the compilation cache, the
run record (settings and versions), the run folder and its inputs, the start and goal of a map's
problem, progress lines and bars. The parsers' shared pieces are cli/parser.py's, the rules for
user errors and signals cli/guard.py's."""

from __future__ import annotations

import os
import platform
import subprocess
import sys
import threading
from pathlib import Path

import jax
import jaxlib
import numpy as np

import p2a_jax
from p2a_jax.cli.parser import COURSE_HELIX, check_problem_options
from p2a_jax.errors import InputError
from p2a_jax.output import io
from p2a_jax.runtime import cache_size, executables, trace_cache
from p2a_jax.world import builtin

#: Column names of flight.csv (`p2a track`, `p2a fly`).
FLIGHT_CSV_HEADER = (
    "t",
    "x",
    "y",
    "z",
    "vx",
    "vy",
    "vz",
    "qw",
    "qx",
    "qy",
    "qz",
    "x_ref",
    "y_ref",
    "z_ref",
    "vx_ref",
    "vy_ref",
    "vz_ref",
)


def enable_compilation_cache(
    prefetch: str | None = None, variant: str | None = None
) -> Path | None:
    """Turn on JAX's persistent compilation cache under the user's cache directory, so a second run
    of the same command does not compile again. P2A_CACHE_DIR overrides the folder, and
    P2A_CACHE_BUDGET_GB the size it is kept within (runtime/cache_size.py).

    prefetch: a command's name, to start loading the executables its last run used in the
    background (runtime/executables.py; the last run of `variant`, a digest of its options,
    where there is one); only for a process that ends with os._exit or calls
    executables.stop() (the `p2a` program), and calls executables.remember() when done.

    A location that cannot be used (not a folder, read-only, no home) turns the cache off with a
    one-line warning on stderr; the command still runs. Returns the folder, or None when off.
    """
    folder = None
    try:
        base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
        folder = Path(os.environ.get("P2A_CACHE_DIR") or Path(base) / "p2a_jax" / "jax")
        folder.mkdir(parents=True, exist_ok=True)
        probe = folder / f".p2a-probe-{os.getpid()}"
        os.close(os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600))
        probe.unlink()
    except (OSError, RuntimeError) as e:
        reason = getattr(e, "strerror", None) or str(e)
        print(
            f"p2a: warning: compilation cache off ({folder or 'no home folder'}: {reason}); "
            "set P2A_CACHE_DIR to a writable folder to keep compiled code between runs",
            file=sys.stderr,
        )
        return None
    try:
        cache_size.budget()
    except InputError as e:  # the run goes on: the cache is pruned within the default budget
        print(
            f"p2a: warning: {e}; keeping the cache within {cache_size.BUDGET / 1024**3:g} GB",
            file=sys.stderr,
        )
    jax.config.update("jax_compilation_cache_dir", str(folder))
    # Every executable is kept, the small ones too: a run compiles a few hundred of them, and
    # compiling them again costs seconds in every fresh process.
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    # and the traced programs whose tracing costs seconds (the refinement's differentiated step)
    traced = trace_cache.enable(folder / "traced")
    if prefetch and traced is not None:
        executables.prefetch(traced, prefetch, variant)
    return folder


def versions() -> dict:
    """What produced a result: p2a_jax, jax, jaxlib, numpy and Python versions, and the git
    commit when the package runs from a checkout (None otherwise)."""
    commit = None
    try:
        out = subprocess.run(
            ["git", "-C", str(Path(p2a_jax.__file__).resolve().parent), "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            timeout=5,
            check=False,
        )
        if out.returncode == 0:
            commit = out.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        pass
    return {
        "p2a_jax": p2a_jax.__version__,
        "jax": jax.__version__,
        "jaxlib": jaxlib.__version__,
        "numpy": np.__version__,
        "python": platform.python_version(),
        "git_commit": commit,
    }


#: Parsed options that do not change a result (where it goes, how much is printed, plumbing).
_NOT_CONFIG = frozenset(
    {"out", "overwrite", "quiet", "no_progress", "func", "writes", "inputs", "checks"}
)


def run_record(args, **settings) -> dict:
    """{"config": every option that changes the result and the library `settings` (e.g. the
    MissionConfig a run used), "versions": versions()}: what a results JSON carries so that it
    can be reproduced."""
    config = {k: v for k, v in vars(args).items() if k not in _NOT_CONFIG}
    return {"config": {**config, **settings}, "versions": versions()}


# ----------------------------------------------------------------------------- option types
# argparse calls these on the text of an option; an ArgumentTypeError becomes the parser's
# one-line usage error (exit 2), before any work.


def point(values) -> tuple[float, float, float]:
    return tuple(float(v) for v in values)


def fmt_point(p) -> str:
    return "(" + ", ".join(f"{float(v):g}" for v in p) + ")"


# ----------------------------------------------------------------------------- inputs


def resolve_reference(text: str) -> Path:
    """A reference CSV named on the command line: a file, or COURSE_HELIX (the course's MP.csv)."""
    if text == COURSE_HELIX and not Path(text).exists():
        return builtin.course_helix_path()
    return Path(text)


def problem_for(map_path: Path):
    """The first problem in problems.txt beside the map that flies it, or None."""
    problems = map_path.parent / "problems.txt"
    if not problems.is_file():
        return None
    for problem in io.read_problems(problems):
        if problem.map_path.resolve() == map_path.resolve():
            return problem
    return None


# ----------------------------------------------------------------------------- outputs


def figure(args, out: Path, name: str) -> Path:
    """The path of figure `name` (no suffix) in the run folder, in the --format asked for."""
    return out / f"{name}.{args.format}"


def input_paths(args) -> list[str]:
    """The files this command reads (its `inputs` options), so no --out may hold them."""
    paths = []
    for name in getattr(args, "inputs", ()):
        value = getattr(args, name, None)
        paths += value if isinstance(value, list) else [value]
    return [p for p in paths if isinstance(p, str)]


def run_folder(args):
    """The command's --out, written atomically under the output rules (io.output_dir)."""
    return io.output_dir(args.out, args.overwrite, f"p2a {args.command}", input_paths(args))


#: Set by --quiet: `say` prints nothing and progress bars stay off (errors and warnings still go
#: to stderr).
QUIET = False


def say(line: str) -> None:
    """One line of progress on stdout (nothing under --quiet)."""
    if not QUIET:
        print(line, flush=True)


def show_progress() -> bool:
    """Progress bars only on a terminal and not under --quiet: piped or captured stderr keeps
    the one-line errors alone."""
    return not QUIET and sys.stderr.isatty()


def progress_bar(total: int, desc: str, unit: str):
    """A tqdm bar on stderr, or None off a terminal or under --quiet (show_progress; the callers
    skip their updates then)."""
    if not show_progress():
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit=unit, leave=False, dynamic_ncols=True)


class StepProgress:
    """Progress bars on stderr (none off a terminal or under --quiet: show_progress); use as a
    context manager, so every bar is closed however the work ends.

    - As `progress(step, total)`: one bar whose total is known at the first call (the video's
      frames).
    - `stage(name, step, total)`: the same per named stage (mission.fly's on_step).
    - `line(text)`: say(text), and after a stage's opening line (one ending in "...") a bar that
      counts the stage's seconds until the next line: the stages that are one compiled call
      cannot report steps, so they show that they are still running.
    """

    def __init__(self, desc: str, unit: str):
        self.desc, self.unit, self.bar = desc, unit, None
        self._ticking: tuple[threading.Event, threading.Thread] | None = None

    def __call__(self, step: int, total: int) -> None:
        self._stop_ticking()
        if self.bar is None:
            self.bar = progress_bar(total, self.desc, self.unit) or False
        if self.bar:
            self.bar.update(1)
            if step + 1 >= total:  # the last step: the bar makes way for the next stage's lines
                self.bar.close()
                self.bar = False

    def stage(self, name: str, step: int, total: int) -> None:
        """`progress(step, total)` for the stage `name`: a new bar when the stage changes."""
        if step == 0 or name != self.desc:
            if self.bar:
                self.bar.close()
            self.desc, self.bar = name, None
        self(step, total)

    def line(self, text: str) -> None:
        self._stop_ticking()
        say(text)
        if text.endswith("...") and show_progress():
            self._start_ticking(text.split()[0])

    def _start_ticking(self, name: str) -> None:
        from tqdm import tqdm

        stop = threading.Event()
        bar = tqdm(desc=name, bar_format="{desc}: {elapsed} ...", leave=False)

        def tick():
            while not stop.wait(0.5):
                bar.refresh()
            bar.close()

        thread = threading.Thread(target=tick, daemon=True)
        thread.start()
        self._ticking = (stop, thread)

    def _stop_ticking(self) -> None:
        if self._ticking is not None:
            stop, thread = self._ticking
            stop.set()
            thread.join()
            self._ticking = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self._stop_ticking()
        if self.bar:
            self.bar.close()


def start_and_goal(args, map_path: Path):
    """--start / --goal, or the map's problem in problems.txt beside it when neither is given.

    Raises:
      InputError: for one of the two without the other, or neither and no problem for the map.
    """
    check_problem_options(args)
    if args.start is not None:
        return point(args.start), point(args.goal)
    problem = problem_for(map_path)
    if problem is None:
        raise InputError(
            f"{map_path}: no problem for this map in problems.txt beside it; "
            "give --start X Y Z --goal X Y Z"
        )
    return problem.start, problem.goal
