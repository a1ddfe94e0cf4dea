"""cli.py: check-map and make-forest; user mistakes give one stderr line and exit status 2."""

from __future__ import annotations

import pytest

from p2a_jax.cli import main
from p2a_jax.maps import make_forest
from p2a_jax.world import load_map


def run(capsys, *argv):
    try:
        code = main(list(argv))
    except SystemExit as e:  # argparse usage errors
        code = e.code
    out, err = capsys.readouterr()
    return code, out, err


def test_check_map_summarises_a_valid_map(capsys, project_maps):
    code, out, err = run(capsys, "check-map", str(project_maps / "window.txt"))
    assert code == 0 and err == ""
    assert "blocks     5" in out
    assert "x [0, 12]  y [0, 8]  z [0, 5] m" in out
    assert "c-space" in out and "% free" in out
    assert len(out.splitlines()) <= 12


@pytest.mark.parametrize(
    "text, expect",
    [
        ("boundary 0 0 0 1 1 1\nblock 0 0 0 1 1\n", "bad.txt:2: 'block' needs 6 numbers"),
        ("", "bad.txt: empty map"),
        ("boundary 0 0 0 1 1 1\nwall 0 0 0 1 1 1\n", "bad.txt:2: unknown keyword 'wall'"),
    ],
)
def test_check_map_reports_one_line_and_exits_2(capsys, tmp_path, text, expect):
    path = tmp_path / "bad.txt"
    path.write_text(text)
    code, out, err = run(capsys, "check-map", str(path))
    assert code == 2 and out == ""
    assert len(err.strip().splitlines()) == 1
    assert expect in err
    assert "Traceback" not in err


def test_usage_errors_are_one_line(capsys):
    code, _, err = run(capsys, "check-map")
    assert code == 2 and len(err.strip().splitlines()) == 1
    code, _, err = run(capsys, "no-such-command")
    assert code == 2 and len(err.strip().splitlines()) == 1


def test_make_forest_writes_a_loadable_reproducible_map(capsys, tmp_path):
    out_file = tmp_path / "f.txt"
    code, out, _ = run(capsys, "make-forest", "--seed", "5", "--out", str(out_file))
    assert code == 0 and "blocks" in out
    world = load_map(out_file)
    assert world.num_blocks == make_forest(seed=5).num_blocks
    code, text, _ = run(capsys, "make-forest", "--seed", "5")
    assert text.splitlines()[1:] == out_file.read_text().splitlines()[1:]


def test_track_disturbance_options_change_the_flight_as_stated(capsys, tmp_path):
    """--start-offset starts the flight there (the first sample), --mass-scale and --gust change
    the flight, and summary.json records all three."""
    import csv
    import json

    import numpy as np

    from p2a_jax import io

    t = np.arange(0.0, 1.5 + 1e-9, 0.05)
    pos = np.stack([0.2 * t, 0 * t, 1 + 0 * t], axis=1)
    ref = tmp_path / "ref.csv"
    io.write_course_csv(ref, pos, np.gradient(pos, 0.05, axis=0), np.zeros_like(pos))

    def fly(name, *extra):
        out = tmp_path / name
        code, _, err = run(capsys, "track", str(ref), "--out", str(out), *extra)
        assert code == 0, err
        with open(out / "flight.csv") as f:
            rows = np.asarray(list(csv.reader(f))[1:], float)
        return json.loads((out / "summary.json").read_text()), rows[:, 1:4]

    base, p0 = fly("base")
    offset, p1 = fly("offset", "--start-offset", "0.3", "-0.2", "0.1")
    heavy, p2 = fly("heavy", "--mass-scale", "1.1")
    gusty, p3 = fly("gusty", "--gust", "0.05", "0", "0", "--seed", "3")
    np.testing.assert_allclose(p0[0], pos[0], atol=1e-6)
    np.testing.assert_allclose(p1[0], pos[0] + [0.3, -0.2, 0.1], atol=1e-6)
    assert offset["start_offset_m"] == pytest.approx([0.3, -0.2, 0.1])
    assert heavy["mass_scale"] == 1.1 and gusty["gust_mean_n"] == [0.05, 0.0, 0.0]
    assert base["start_offset_m"] == [0, 0, 0] and base["mass_scale"] == 1.0
    # A heavier vehicle on the nominal throttle model sags; a +x force pushes it along +x.
    assert p2[-1, 2] < p0[-1, 2] - 1e-3
    assert np.mean(p3[:, 0] - p0[:, 0]) > 1e-3
    for bad in (["--mass-scale", "0"], ["--gust", "nan", "0", "0"]):
        code, _, err = run(capsys, "track", str(ref), "--out", str(tmp_path / "x"), *bad)
        assert code == 2 and len(err.splitlines()) == 1


def test_version_prints_the_package_version(capsys):
    import p2a_jax

    code, text, _ = run(capsys, "--version")
    assert code == 0 and text.strip() == f"p2a {p2a_jax.__version__}"
