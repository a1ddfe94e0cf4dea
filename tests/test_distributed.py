"""distributed.py and `p2a sweep`: the work split covers every item once and in order; a sweep over
2 local processes (jax.distributed, gloo) gives the rows of a 1-process run, whatever the split;
the gain sweep's rows are the flights they name; launch and grid mistakes are one-line errors.

The multi-process runs are the CLI in subprocesses (a process joins a cluster once, before JAX
starts), at small sizes."""

from __future__ import annotations

import csv
import os
import socket
import subprocess
import sys

import jax
import numpy as np
import pytest
from test_cli import run as _run

from p2a_jax.errors import InputError
from p2a_jax.flight import control
from p2a_jax.flight import rollout as ro
from p2a_jax.output import io
from p2a_jax.parallel import distributed

TIMEOUT = 300
#: map4 at a 0.05 m margin: 3 of seeds 0 ... 7 solve within 250 iterations (both outcomes appear).
SEEDS = ["map4", "--iterations", "80", "--margin", "0.05"]


def _p2a(*argv, cwd=None):
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}  # p2a sets it per process
    return subprocess.run(
        [sys.executable, "-m", "p2a_jax.cli", *argv],
        env=env,
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=TIMEOUT,
    )


def _rows(folder) -> list[dict]:
    with open(folder / "results.csv", newline="") as f:
        return list(csv.DictReader(f))


@pytest.mark.parametrize("n", [1, 2, 7, 8, 13])
@pytest.mark.parametrize("count", [1, 2, 3, 5])
def test_blocks_cover_every_item_once_in_order(n, count):
    m = -(-n // count)
    seen = []
    for i in range(count):
        start, stop = distributed.block(n, count, i)
        assert 0 <= stop - start <= m
        # Padded to m and concatenated in process order, item k sits at position k.
        assert start == min(i * m, n)
        seen += range(start, stop)
    assert seen == list(range(n))


def test_gain_points_set_the_swept_components_in_every_row():
    base = control.Gains.tuned()  # a two-row schedule
    grid = [
        distributed.GridAxis("pos_kp.xy=1,2", "pos_kp", (0, 1), np.array([1.0, 2.0])),
        distributed.GridAxis("vel_kd.z=0,0.1,0.2", "vel_kd", (2,), np.array([0.0, 0.1, 0.2])),
    ]
    gains, coords = distributed.gain_points(base, grid)
    assert coords.shape == (6, 2) and coords[:, 0].tolist() == [1, 1, 1, 2, 2, 2]
    stack = np.asarray(base.stack())  # (R, 6, 3)
    for g, (kp, kd) in enumerate(coords):
        expect = stack.copy()
        expect[:, 0, :2] = kp
        expect[:, 5, 2] = kd
        np.testing.assert_array_equal(np.asarray(gains.rows.stack())[g], expect)
        np.testing.assert_array_equal(gains.knots[g], base.knots)
    with pytest.raises(InputError, match="already swept"):
        distributed.gain_points(base, [grid[0], grid[0]])


def test_two_processes_give_the_rows_of_one(tmp_path):
    one = _p2a("sweep", "seeds", *SEEDS, "--seeds", "8", "--out", str(tmp_path / "one"))
    assert one.returncode == 0, one.stderr[-3000:]
    # Another split: seeds 1 ... 7 over 2 processes (blocks of 4, the second padded).
    two = _p2a(
        "sweep",
        "seeds",
        *SEEDS,
        "--seed",
        "1",
        "--seeds",
        "7",
        "--processes",
        "2",
        "--out",
        str(tmp_path / "two"),
    )
    assert two.returncode == 0, two.stderr[-3000:]
    assert "[Gloo]" not in two.stdout
    a, b = _rows(tmp_path / "one")[1:], _rows(tmp_path / "two")
    assert [r["seed"] for r in b] == [str(s) for s in range(1, 8)]
    assert 0 < sum(r["solved"] == "1" for r in a) < len(a)  # both outcomes are compared
    for ra, rb in zip(a, b, strict=True):
        assert {k: ra[k] for k in ra if k != "cost_m"} == {k: rb[k] for k in rb if k != "cost_m"}
        assert (ra["cost_m"] == "") == (rb["cost_m"] == "")
        if ra["cost_m"]:
            assert float(rb["cost_m"]) == pytest.approx(float(ra["cost_m"]), rel=1e-5)
    summary = io.read_json(tmp_path / "two" / "summary.json")
    assert summary["processes"] == 2 and summary["seeds"] == 7
    assert summary["solved"] == sum(r["solved"] == "1" for r in b)
    assert summary["planner_iterations_per_s"] > 0 and summary["config"]["iterations"] == 80


def test_gain_sweep_rows_are_the_flights_they_name(tmp_path, course_helix_csv):
    out = tmp_path / "gains"
    done = _p2a(
        "sweep",
        "gains",
        "course-helix",
        "--grid",
        "pos_kp.xy=0.5:2:2",
        "vel_kp=1,4",
        "--duration",
        "1",
        "--out",
        str(out),
    )
    assert done.returncode == 0, done.stderr[-3000:]
    rows = _rows(out)
    assert [(float(r["pos_kp.xy"]), float(r["vel_kp"])) for r in rows] == [
        (0.5, 1.0),
        (0.5, 4.0),
        (2.0, 1.0),
        (2.0, 4.0),
    ]
    # The oracle: the same gain sets built by hand, flown in one batch here.
    ref = ro.reference_from_course(io.read_course_csv(course_helix_csv), dt=0.01)
    ref = jax.tree.map(lambda x: x[:101], ref)
    base = control.Gains.tuned()
    sets = []
    for r in rows:
        stack = np.asarray(base.stack()).copy()
        stack[:, 0, :2] = float(r["pos_kp.xy"])
        stack[:, 3, :] = float(r["vel_kp"])
        sets.append(control.GainSchedule(control.Gains.unstack(stack), base.knots, base.variable))
    m = ro.fly_batch(sets, ref)
    for g, r in enumerate(rows):
        assert float(r["tracking_rmse_m"]) == pytest.approx(float(m.pos_rmse[g]), rel=1e-4)
        assert float(r["max_tracking_error_m"]) == pytest.approx(float(m.max_pos_error[g]), 1e-4)
        assert r["diverged"] == str(int(m.diverged[g]))
        assert r["reached_goal"] == str(int(m.reached_goal[g]))
    summary = io.read_json(out / "summary.json")
    assert summary["steps"] == 101 and summary["flights"] == 4 and summary["processes"] == 1


def test_processes_given_different_work_are_refused(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    procs = [
        subprocess.Popen(
            [
                sys.executable,
                "-m",
                "p2a_jax.cli",
                "sweep",
                "seeds",
                *SEEDS,
                "--seeds",
                str(seeds),
                "--coordinator",
                f"127.0.0.1:{port}",
                "--num-processes",
                "2",
                "--process-id",
                str(i),
                "--join-timeout",
                "60",
                "--out",
                str(tmp_path / "out"),
            ],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for i, seeds in enumerate((8, 9))
    ]
    for p in procs:
        _, err = p.communicate(timeout=TIMEOUT)
        assert p.returncode == 2, err[-3000:]
        assert "process(es) 1 run a different sweep than process 0" in err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    "argv, expect",
    [
        (["gains", "course-helix", "--grid", "pos_kq=1:2:3"], "unknown gain 'pos_kq'"),
        (["gains", "course-helix", "--grid", "pos_kp.xw=1:2:3"], "must be some of x, y, z"),
        (["gains", "course-helix", "--grid", "pos_kp=1:2"], "values are not LO:HI:N"),
        (["gains", "course-helix", "--grid", "pos_kp=-1,2"], "must be finite and >= 0"),
        (["gains", "course-helix", "--grid", "pos_kp=0:2:3:log"], "a log grid needs LO, HI > 0"),
        (["gains", "course-helix", "--grid", "pos_kp=1,2", "pos_kp.z=3"], "already swept"),
        (
            [
                "seeds",
                "map4",
                "--coordinator",
                "127.0.0.1:1",
                "--num-processes",
                "2",
                "--process-id",
                "2",
            ],
            "--process-id 2 must be in 0 ... 1",
        ),
        (
            [
                "seeds",
                "map4",
                "--processes",
                "2",
                "--coordinator",
                "127.0.0.1:1",
                "--num-processes",
                "2",
                "--process-id",
                "0",
            ],
            "give either --processes P or",
        ),
        (["seeds", "map4", "--coordinator", "127.0.0.1:1"], "needs all three of"),
        (["seeds", "map4", "--coordinator", "nohost"], "is not HOST:PORT"),
        (["seeds", "map4", "--processes", "0"], "must be in 1 ... 64"),
    ],
)
def test_launch_and_grid_mistakes_are_one_line(capsys, tmp_path, argv, expect):
    code, out, err = _run(capsys, "sweep", *argv, "--out", str(tmp_path / "out"))
    assert code == 2 and out == ""
    assert len(err.strip().splitlines()) == 1 and expect in err, err
    assert not (tmp_path / "out").exists()


def test_a_missing_coordinator_is_one_line(capsys, tmp_path):
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    code, _, err = _run(
        capsys,
        "sweep",
        "seeds",
        "map4",
        "--coordinator",
        f"127.0.0.1:{port}",
        "--num-processes",
        "2",
        "--process-id",
        "1",
        "--join-timeout",
        "1",
        "--out",
        str(tmp_path / "out"),
    )
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert "no process 0 answered within 1 s" in err
