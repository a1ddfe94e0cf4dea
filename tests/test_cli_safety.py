"""The output and input rules of every command: outputs never destroy what p2a did not write, and
every bad input ends in one line on stderr with exit status 2, before any work, leaving nothing.

Each case checks the exit code, that stderr is exactly one line, that the files around it are
byte-identical afterwards and that no temporary folder is left behind.
"""

from __future__ import annotations

import json
import os
import signal
import stat
import string
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from p2a_jax import mission, planning
from p2a_jax.cli import guarded, main
from p2a_jax.errors import InputError
from p2a_jax.output import io, plotting
from p2a_jax.output.io import RUN_MARKER
from p2a_jax.runtime import resources

WINDOW = Path(__file__).resolve().parent.parent / "maps" / "window.txt"
PROBLEM = ["--start", "1.5", "2", "1", "--goal", "10.5", "6", "4"]


def run(capsys, *argv):
    try:
        code = main([str(a) for a in argv])
    except SystemExit as e:  # argparse usage errors
        code = e.code
    out, err = capsys.readouterr()
    return code, out, err


def snapshot(folder: Path) -> dict:
    """Every path under `folder` with its bytes (None for folders) and mode."""
    out = {}
    for p in sorted(folder.rglob("*")):
        data = None if p.is_dir() else p.read_bytes()
        out[str(p.relative_to(folder))] = (data, stat.S_IMODE(p.lstat().st_mode))
    return out


def leftovers(folder: Path) -> list[str]:
    """Temporary or probe entries p2a may never leave behind."""
    return [
        p.name
        for p in folder.rglob("*")
        if "p2a-tmp" in p.name
        or "p2a-probe" in p.name
        or "p2a-old" in p.name
        or p.name.endswith(".tmp")
    ]


def refused(code, out, err, *words):
    assert code == 2, (code, out, err)
    assert len(err.splitlines()) == 1 and err.endswith("\n"), err
    assert "Traceback" not in err
    for w in words:
        assert w in err, (w, err)


@pytest.fixture
def no_planning(monkeypatch):
    """Any planning (or flying) fails the test: refusals must come before the work."""

    def boom(*args, **kwargs):
        raise AssertionError("work started before the input was refused")

    for owner in (planning, planning.solver):
        monkeypatch.setattr(owner, "solve", boom)
    for owner in (mission, mission.pipeline):
        monkeypatch.setattr(owner, "fly", boom)


@pytest.fixture
def read_only(monkeypatch):
    """Make a folder read-only. Permission bits do not stop root, so for root every creation
    below the folder is refused at the os calls all of p2a's writers go through (os.mkdir,
    os.open), as a read-only mount would."""
    made = []

    def make(folder: Path) -> Path:
        folder = Path(folder).resolve()
        if os.geteuid() != 0:
            folder.chmod(0o555)
            made.append(folder)
            return folder
        real_mkdir, real_open = os.mkdir, os.open

        def blocked(path) -> bool:
            p = Path(os.path.abspath(path))
            return p == folder or folder in p.parents

        def mkdir(path, mode=0o777, *args, **kwargs):
            if blocked(path):
                raise PermissionError(13, "Permission denied", str(path))
            return real_mkdir(path, mode, *args, **kwargs)

        def open_(path, flags, mode=0o777, *args, **kwargs):
            if flags & os.O_CREAT and blocked(path):
                raise PermissionError(13, "Permission denied", str(path))
            return real_open(path, flags, mode, *args, **kwargs)

        monkeypatch.setattr(os, "mkdir", mkdir)
        monkeypatch.setattr(os, "open", open_)
        return folder

    yield make
    for folder in made:
        folder.chmod(0o755)


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    """A 1.5 s course CSV: a short, cheap flight for the commands that must succeed."""
    t = np.arange(0.0, 1.5 + 1e-9, 0.05)
    pos = np.stack([0.2 * t, 0 * t, 1 + 0 * t], axis=1)
    vel = np.gradient(pos, 0.05, axis=0)
    path = tmp_path_factory.mktemp("ref") / "ref.csv"
    io.write_course_csv(path, pos, vel, np.zeros_like(pos))
    return path


# ----------------------------------------------------------------------------- output folders


def test_a_foreign_folder_is_refused_before_planning(capsys, tmp_path, no_planning):
    keep = tmp_path / "keep"
    keep.mkdir()
    (keep / "notes.txt").write_text("my notes")
    (keep / "sub").mkdir()
    (keep / "sub" / "data.bin").write_bytes(bytes(range(256)))
    before = snapshot(tmp_path)
    code, out, err = run(capsys, "plan", WINDOW, *PROBLEM, "--out", keep)
    refused(code, out, err, str(keep), "--overwrite", RUN_MARKER)
    assert snapshot(tmp_path) == before and leftovers(tmp_path) == []


def test_an_output_holding_the_input_map_is_refused_even_with_overwrite(
    capsys, tmp_path, no_planning
):
    maps = tmp_path / "maps"
    maps.mkdir()
    (maps / "window.txt").write_bytes(WINDOW.read_bytes())
    before = snapshot(tmp_path)
    for extra in ([], ["--overwrite"]):
        code, out, err = run(capsys, "plan", maps / "window.txt", *PROBLEM, "--out", maps, *extra)
        refused(code, out, err, "holds the input")
    assert snapshot(tmp_path) == before and leftovers(tmp_path) == []


def test_an_existing_file_is_refused_and_replaced_only_with_overwrite(capsys, tmp_path, reference):
    target = tmp_path / "result"
    target.write_text("precious")
    before = snapshot(tmp_path)
    code, out, err = run(capsys, "track", reference, "--no-tune", "--out", target)
    refused(code, out, err, "existing file", "--overwrite")
    assert snapshot(tmp_path) == before and leftovers(tmp_path) == []
    code, _, _ = run(capsys, "track", reference, "--no-tune", "--out", target, "--overwrite")
    assert code == 0 and (target / "summary.json").is_file() and (target / RUN_MARKER).is_file()
    assert leftovers(tmp_path) == []


@pytest.mark.parametrize("name", [".", "..", ""])
def test_current_parent_and_empty_outputs_are_refused(
    capsys, tmp_path, monkeypatch, name, no_planning
):
    work = tmp_path / "work"
    work.mkdir()
    (work / "mine.txt").write_text("x")
    monkeypatch.chdir(work)
    before = snapshot(tmp_path)
    for extra in ([], ["--overwrite"]):
        code, out, err = run(capsys, "plan", WINDOW, *PROBLEM, "--out", name, *extra)
        refused(code, out, err, "--out")
    assert snapshot(tmp_path) == before and leftovers(tmp_path) == []


def test_a_parent_that_is_a_file_is_refused(capsys, tmp_path, no_planning):
    (tmp_path / "afile").write_text("x")
    before = snapshot(tmp_path)
    code, out, err = run(capsys, "plan", WINDOW, *PROBLEM, "--out", tmp_path / "afile" / "run")
    refused(code, out, err, "is a file")
    assert snapshot(tmp_path) == before and leftovers(tmp_path) == []


def test_an_unwritable_location_is_refused(capsys, tmp_path, read_only, no_planning):
    (tmp_path / "locked").mkdir()
    locked = read_only(tmp_path / "locked")
    before = snapshot(tmp_path)
    code, out, err = run(capsys, "plan", WINDOW, *PROBLEM, "--out", locked / "a" / "run")
    refused(code, out, err, "cannot write")
    assert snapshot(tmp_path) == before and leftovers(tmp_path) == []


def test_a_run_folder_is_replaced_with_the_umask_and_a_marker(capsys, tmp_path, reference):
    target = tmp_path / "deep" / "run"
    old = os.umask(0o022)
    try:
        assert run(capsys, "track", reference, "--no-tune", "--out", target)[0] == 0
        first = json.loads((target / "summary.json").read_text())
        (target / "stale.txt").write_text("from an earlier run")
        # The marker says p2a wrote it: replaced.
        code, _, err = run(capsys, "track", reference, "--no-tune", "--out", target)
    finally:
        os.umask(old)
    assert code == 0 and err == ""
    assert not (target / "stale.txt").exists()
    again = json.loads((target / "summary.json").read_text())
    assert again["tracking_rmse_m"] == first["tracking_rmse_m"]  # a fresh, equal result
    marker = json.loads((target / RUN_MARKER).read_text())
    assert marker["command"] == "p2a track" and "p2a_jax" in marker
    for folder in (tmp_path / "deep", target):
        assert stat.S_IMODE(folder.stat().st_mode) == 0o755, folder
    assert stat.S_IMODE((target / "summary.json").stat().st_mode) == 0o644
    assert leftovers(tmp_path) == []


def test_overwrite_replaces_a_foreign_folder(capsys, tmp_path, reference):
    keep = tmp_path / "keep"
    keep.mkdir()
    (keep / "notes.txt").write_text("mine")
    code, _, _ = run(capsys, "track", reference, "--no-tune", "--out", keep, "--overwrite")
    assert code == 0 and not (keep / "notes.txt").exists() and (keep / RUN_MARKER).is_file()


def test_sigterm_while_writing_figures_keeps_the_old_result(
    capsys, tmp_path, reference, monkeypatch
):
    target = tmp_path / "run"
    assert run(capsys, "track", reference, "--no-tune", "--out", target)[0] == 0
    before = snapshot(tmp_path)
    real = plotting.plot_flight_3d

    def slow_figure(*args, **kwargs):
        real(*args, **kwargs)  # the figure is being written into the temporary folder ...
        os.kill(os.getpid(), signal.SIGTERM)  # ... when the signal arrives
        time.sleep(30)  # the handler interrupts this
        raise AssertionError("SIGTERM was not handled")

    monkeypatch.setattr(plotting, "plot_flight_3d", slow_figure)
    handler = signal.getsignal(signal.SIGTERM)
    code, out, err = run(capsys, "track", reference, "--no-tune", "--out", target)
    assert code == 143 and err == "p2a track: terminated\n"
    assert snapshot(tmp_path) == before and leftovers(tmp_path) == []
    assert signal.getsignal(signal.SIGTERM) is handler  # the CLI put the old handler back


# ----------------------------------------------------------------------------- the cache


@pytest.mark.parametrize("where", ["xdg-file", "cache-read-only", "home-read-only"])
def test_a_bad_cache_location_warns_and_runs(capsys, tmp_path, monkeypatch, read_only, where):
    monkeypatch.delenv("P2A_CACHE_DIR", raising=False)
    monkeypatch.delenv("XDG_CACHE_HOME", raising=False)
    if where == "xdg-file":
        (tmp_path / "afile").write_text("x")
        monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "afile"))
    elif where == "cache-read-only":
        (tmp_path / "cache").mkdir()
        monkeypatch.setenv("P2A_CACHE_DIR", str(read_only(tmp_path / "cache")))
    else:
        (tmp_path / "home").mkdir()
        monkeypatch.setenv("HOME", str(read_only(tmp_path / "home")))
    before = snapshot(tmp_path)
    # make-forest: the cheapest command that loads the numeric code (check-map answers without)
    code, out, err = run(capsys, "make-forest", "--trees", "3")
    assert code == 0 and out.count("\nblock ") >= 3
    assert len(err.splitlines()) == 1 and "compilation cache off" in err
    assert snapshot(tmp_path) == before


# ----------------------------------------------------------------------------- options


@pytest.mark.parametrize(
    "argv, words",
    [
        (["--dt", "0"], "--dt"),
        (["--dt", "-0.01"], "--dt"),
        (["--dt", "nan"], "--dt"),
        (["--dt", "0.5"], "--dt"),
        (["--dt", "1e-6"], "budget"),
    ],
)
def test_track_refuses_bad_numbers_before_flying(capsys, tmp_path, reference, argv, words):
    code, out, err = run(capsys, "track", reference, *argv, "--out", tmp_path / "run")
    refused(code, out, err, words)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    "argv, words",
    [
        (["--trees", "-1"], "--trees"),
        (["--trees", "0"], "--trees"),
        (["--size", "0", "0", "0"], "--size"),
        (["--size", "nan", "20", "8"], "--size"),
        (["--size", "6", "1", "1"], "cell"),
        (["--seed", "-1"], "seed"),
        (["--seed", str(2**32)], "seed"),
        (["--seed", "1.5"], "seed"),
        (["--seed", "abc"], "seed"),
    ],
)
def test_make_forest_refuses_bad_numbers(capsys, tmp_path, argv, words):
    code, out, err = run(capsys, "make-forest", *argv, "--out", tmp_path / "f.txt")
    refused(code, out, err, words)
    assert list(tmp_path.iterdir()) == []


def test_make_forest_output_file_rules(capsys, tmp_path):
    existing = tmp_path / "forest.txt"
    existing.write_text("my map")
    (tmp_path / "folder").mkdir()
    before = snapshot(tmp_path)
    for out_path, words in [
        (existing, "--overwrite"),
        (tmp_path / "folder", "is a folder"),
        (tmp_path / "missing" / "f.txt", "missing"),
    ]:
        refused(*run(capsys, "make-forest", "--out", out_path), words)
    assert snapshot(tmp_path) == before and leftovers(tmp_path) == []
    code, _, _ = run(capsys, "make-forest", "--out", existing, "--overwrite")
    assert code == 0 and existing.read_text().startswith("# forest made by")
    assert leftovers(tmp_path) == []


@pytest.mark.parametrize("margin", ["-0.1", "nan", "inf"])
def test_check_map_refuses_a_bad_margin(capsys, margin):
    refused(*run(capsys, "check-map", WINDOW, "--margin", margin), "--margin")


@pytest.mark.parametrize("command", ["plan", "fly"])
def test_a_map_with_no_room_for_the_robot_says_so(capsys, tmp_path, command):
    low = tmp_path / "low.txt"
    low.write_text("boundary 0 0 0 5 5 0.4\n")  # lower than the 0.5 m robot
    ends = ["--start", "1", "1", "0.2", "--goal", "4", "4", "0.2"]
    code, out, err = run(capsys, command, low, *ends, "--out", tmp_path / "r")
    refused(code, out, err, "no room for the robot in z")
    assert "keep" not in err  # never an empty "keep z in (a, b)" range
    assert [p.name for p in tmp_path.iterdir()] == ["low.txt"]


def test_plan_at_a_margin_leaving_no_room_says_so(capsys, tmp_path):
    code, out, err = run(capsys, "plan", WINDOW, *PROBLEM, "--margin", "3", "--out", tmp_path / "r")
    refused(code, out, err, "no room", "margin 3")
    assert list(tmp_path.iterdir()) == []


# ----------------------------------------------------------------------------- resource guards


@pytest.mark.parametrize(
    "argv, words",
    [
        (["--planners", "100000"], ["GB", "at most", "planners"]),
        (["--iterations", "10000000"], ["budget", "at most", "iterations"]),
    ],
)
def test_plans_that_cannot_fit_are_refused_up_front(capsys, tmp_path, monkeypatch, argv, words):
    monkeypatch.setattr(resources, "available_bytes", lambda: 8 * 2**30)  # any machine: 8 GB
    code, out, err = run(capsys, "plan", WINDOW, *PROBLEM, *argv, "--out", tmp_path / "r")
    refused(code, out, err, *words)
    assert list(tmp_path.iterdir()) == []


def test_the_largest_plan_the_guard_names_fits(monkeypatch):
    monkeypatch.setattr(resources, "available_bytes", lambda: 8 * 2**30)
    resources.check_planning(8, 2000)  # the default fits
    with pytest.raises(InputError, match=r"at most (\d+) planners") as e:
        resources.check_planning(200_000, 2000)
    most = int(e.value.args[0].split("at most ")[1].split()[0])
    assert 0 < most < 200_000
    resources.check_planning(most, 2000)  # the named limit itself is accepted
    with pytest.raises(InputError, match="at most"):
        resources.check_planning(most + 1, 2000)


# ----------------------------------------------------------------------------- consistency


@pytest.mark.parametrize("command", ["plan", "fly"])
def test_start_equal_to_goal_is_refused_the_same_way(capsys, tmp_path, command):
    ends = ["--start", "1.5", "2", "1", "--goal", "1.5", "2", "1"]
    code, out, err = run(capsys, command, WINDOW, *ends, "--out", tmp_path / "r")
    refused(code, out, err, "start and goal are the same point")
    assert list(tmp_path.iterdir()) == []


def test_a_byte_order_mark_is_accepted(capsys, tmp_path):
    path = tmp_path / "bom.txt"
    path.write_bytes(b"\xef\xbb\xbf" + WINDOW.read_bytes())
    code, out, err = run(capsys, "check-map", path)
    assert code == 0 and err == "" and "blocks     5" in out


@pytest.mark.parametrize("seed", ["-1", str(2**32), "1.5"])
def test_plan_refuses_a_seed_that_is_not_a_32_bit_count(capsys, tmp_path, seed, no_planning):
    code, out, err = run(capsys, "plan", WINDOW, *PROBLEM, "--seed", seed, "--out", tmp_path / "r")
    refused(code, out, err, "--seed")


def test_a_huge_boundary_is_refused_without_a_warning(capsys, tmp_path):
    path = tmp_path / "huge.txt"
    path.write_text("boundary 0 0 0 1e30 1e30 1e30\n")
    refused(*run(capsys, "check-map", path), "huge.txt:1", "out of range")


# ----------------------------------------------------------------------------- garbage maps

_TOKENS = st.sampled_from(
    [
        "boundary",
        "block",
        "#",
        "nan",
        "inf",
        "-inf",
        "1e30",
        "1e400",
        "-0",
        "0",
        "1",
        "2.5",
        "x",
        "\t",
        "  ",
        "\n",
        "\r\n",
        "\x00",
        "\ufeff",
        "255",
        "256",
        "-1",
        "1e5",
        "100001",
    ]
)
_NUMBER = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(-(10**6), 10**6).map(str),
)
_LINE = st.one_of(
    st.lists(st.one_of(_TOKENS, _NUMBER), max_size=10).map(" ".join),
    st.builds(lambda nums: "boundary " + " ".join(nums), st.lists(_NUMBER, min_size=6, max_size=6)),
    st.builds(lambda nums: "block " + " ".join(nums), st.lists(_NUMBER, min_size=6, max_size=9)),
    st.text(alphabet=string.printable, max_size=40),
)
_GARBAGE = st.one_of(
    st.binary(max_size=200),
    st.lists(_LINE, max_size=8).map(lambda lines: "\n".join(lines).encode("utf-8", "replace")),
    st.just(b"boundary 0 0 0 4 4 4\nblock 1 1 0 2 2 4\n"),
)


@settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(data=_GARBAGE)
def test_check_map_accepts_or_refuses_garbage_in_one_line(capsys, tmp_path, data):
    path = tmp_path / "garbage.txt"
    path.write_bytes(data)
    code, out, err = run(capsys, "check-map", path)
    if code == 0:
        assert err == "" and "blocks" in out
    else:
        refused(code, out, err, "garbage.txt")


# ----------------------------------------------------------------------------- experiments

EXPERIMENTS = Path(__file__).resolve().parent.parent / "experiments"


@pytest.mark.parametrize("script", sorted(p.stem for p in EXPERIMENTS.glob("*.py")))
def test_every_experiment_refuses_a_foreign_output_folder_up_front(
    capsys, tmp_path, monkeypatch, script
):
    import importlib.util

    monkeypatch.syspath_prepend(str(EXPERIMENTS))  # experiments import each other by name
    spec = importlib.util.spec_from_file_location(f"_exp_{script}", EXPERIMENTS / f"{script}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    keep = tmp_path / "keep"
    keep.mkdir()
    (keep / "notes.txt").write_text("mine")
    before = snapshot(tmp_path)
    code = guarded(script, lambda: module.main(["--out", str(keep)]))
    out, err = capsys.readouterr()
    refused(code, out, err, str(keep), "--overwrite")
    assert snapshot(tmp_path) == before and leftovers(tmp_path) == []


def test_a_closed_output_pipe_ends_quietly(tmp_path):
    """`p2a maps | head -1`: the reader goes away; no traceback, exit status 141."""
    import subprocess
    import sys

    p2a = Path(sys.executable).parent / "p2a"
    with subprocess.Popen(
        [str(p2a), "maps"], stdout=subprocess.PIPE, stderr=subprocess.PIPE
    ) as proc:
        proc.stdout.close()  # before the command writes its first line
        err = proc.stderr.read().decode()
        assert proc.wait(timeout=120) == 141
    assert "Traceback" not in err and "BrokenPipe" not in err
