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
