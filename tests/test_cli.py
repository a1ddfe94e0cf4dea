"""The p2a command: check-map and make-forest, track's options, the conventions every command
shares (help with defaults, --quiet, figure formats, one default gain set and margin); user
mistakes give one stderr line and exit status 2."""

from __future__ import annotations

import argparse
import ast
import subprocess
import sys
import time

import numpy as np
import pytest

from p2a_jax.cli import build_parser, common, light, main
from p2a_jax.cli.parser import check_inputs
from p2a_jax.errors import InputError, MapError
from p2a_jax.flight.config import GAIN_PRESET_NAMES
from p2a_jax.mission.pipeline import MissionConfig
from p2a_jax.output import io
from p2a_jax.world import builtin
from p2a_jax.world.forest import make_forest
from p2a_jax.world.mapfile import load_map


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

    from p2a_jax.output import io

    t = np.arange(0.0, 1.5 + 1e-9, 0.05)
    pos = np.stack([0.2 * t, 0 * t, 1 + 0 * t], axis=1)
    ref = tmp_path / "ref.csv"
    io.write_course_csv(ref, pos, np.gradient(pos, 0.05, axis=0), np.zeros_like(pos))

    def fly(name, *extra):
        out = tmp_path / name
        code, text, err = run(
            capsys, "track", str(ref), "--out", str(out), "--gains", "tuned", *extra
        )
        assert code == 0, err
        with open(out / "flight.csv") as f:
            rows = np.asarray(list(csv.reader(f))[1:], float)
        fly.stdout = text
        return json.loads((out / "summary.json").read_text()), rows[:, 1:4]

    base, p0 = fly("base")
    assert "tracking" in fly.stdout
    assert base["config"]["gains"] == "tuned" and base["versions"]["p2a_jax"]
    offset, p1 = fly("offset", "--start-offset", "0.3", "-0.2", "0.1")
    heavy, p2 = fly("heavy", "--mass-scale", "1.1")
    gusty, p3 = fly("gusty", "--gust", "0.05", "0", "0", "--seed", "3")
    np.testing.assert_allclose(p0[0], pos[0], atol=1e-6)
    np.testing.assert_allclose(p1[0], pos[0] + [0.3, -0.2, 0.1], atol=1e-6)
    assert offset["start_offset_m"] == pytest.approx([0.3, -0.2, 0.1])
    assert heavy["mass_scale"] == 1.1 and gusty["gust_mean_n"] == [0.05, 0.0, 0.0]
    assert base["start_offset_m"] == [0, 0, 0] and base["mass_scale"] == 1.0
    assert base["feedforward_lead_s"] == 0.3  # tuning's, as p2a fly's lead candidates
    course, p4 = fly("course", "--lead", "0")  # the line has no acceleration to lead
    assert course["feedforward_lead_s"] == 0.0
    np.testing.assert_allclose(p4, p0, atol=1e-6)
    # A heavier vehicle on the nominal throttle model sags, and a +x force pushes it along +x;
    # the inner loop's estimates take most of both back.
    heavy0, p5 = fly("heavy-course", "--mass-scale", "1.1", "--estimate-tau", "0")
    gusty0, p6 = fly(
        "gusty-course", "--gust", "0.05", "0", "0", "--seed", "3", "--estimate-tau", "0"
    )
    assert heavy0["estimate_tau_s"] == 0.0 and base["estimate_tau_s"] == 0.5
    assert p5[-1, 2] < p0[-1, 2] - 1e-3
    assert abs(p2[-1, 2] - p0[-1, 2]) < 0.5 * abs(p5[-1, 2] - p0[-1, 2])
    assert np.mean(p6[:, 0] - p0[:, 0]) > 1e-3
    assert abs(p3[-1, 0] - p0[-1, 0]) < 0.5 * abs(p6[-1, 0] - p0[-1, 0])
    for bad in (
        ["--mass-scale", "0"],
        ["--gust", "nan", "0", "0"],
        ["--lead", "-1"],
        ["--estimate-tau", "-1"],
    ):
        code, _, err = run(capsys, "track", str(ref), "--out", str(tmp_path / "x"), *bad)
        assert code == 2 and len(err.splitlines()) == 1


def test_version_prints_the_package_version(capsys):
    import p2a_jax

    code, text, _ = run(capsys, "--version")
    assert code == 0 and text.strip() == f"p2a {p2a_jax.__version__}"


def test_quiet_prints_nothing_and_figures_take_format_and_dpi(capsys, tmp_path):
    t = np.arange(0.0, 1.0 + 1e-9, 0.05)
    pos = np.stack([0.2 * t, 0 * t, 1 + 0 * t], axis=1)
    ref = tmp_path / "ref.csv"
    io.write_course_csv(ref, pos, np.gradient(pos, 0.05, axis=0), np.zeros_like(pos))
    out = tmp_path / "svg"
    code, text, err = run(
        capsys,
        "track",
        str(ref),
        "--out",
        str(out),
        "-q",
        "--no-tune",
        "--format",
        "svg",
        "--dpi",
        "80",
    )
    assert code == 0 and text == "", err
    assert (out / "tracking.svg").read_text().lstrip().startswith(("<?xml", "<svg"))
    assert (out / "flight_3d.svg").is_file() and not (out / "tracking.png").exists()
    code, text, _ = run(capsys, "check-map", "map1", "--quiet")
    assert code == 0 and text == ""
    code, _, err = run(capsys, "track", str(ref), "--out", str(out), "--format", "jpg")
    assert code == 2 and "--format" in err


def _subparsers(parser=None, prefix=""):
    """{"fly": parser, ..., "sweep seeds": parser}: every command, nested ones too."""
    parser = parser or build_parser()
    found = {}
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                found[prefix + name] = sub
                found.update(_subparsers(sub, f"{prefix}{name} "))
    return found


def test_every_option_has_help_and_its_default_is_shown():
    for name, parser in _subparsers().items():
        text = " ".join(parser.format_help().split())
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                continue  # its commands are checked themselves
            assert action.help, f"p2a {name} {action.option_strings or action.dest}: no help"
            default = action.default
            if (
                action.option_strings
                and isinstance(default, (int, float, str))
                and not (isinstance(default, bool) or action.default == argparse.SUPPRESS)
            ):
                shown = f"{default:g}" if isinstance(default, float) else str(default)
                assert f"default {shown}" in text, (name, action.dest)


def test_a_flag_shows_no_default():
    # `--no-tune` stores False into `tune`, whose default True is not the flag's: "(default
    # True)" beside it reads as though the flag were on by default.
    for name, parser in _subparsers().items():
        text = " ".join(parser.format_help().split())
        assert "(default True)" not in text and "(default False)" not in text, name
    help_text = " ".join(_subparsers()["fly"].format_help().split())
    assert "--no-tune fly the kept flight" in help_text


def test_a_runs_prefetch_variant_follows_what_it_computes_not_where_it_writes():
    from p2a_jax.cli.app import _variant

    def variant(*argv):
        return _variant(build_parser().parse_args(["fly", "map1", *argv]))

    plain = variant()
    assert variant("--out", "elsewhere", "--overwrite", "-q", "--dpi", "90") == plain
    assert (
        len(
            {
                plain,
                variant("--no-tune"),
                variant("--seed", "3"),
                variant("--goal", "1", "1", "1", "--start", "9", "9", "2"),
            }
        )
        == 4
    )


def test_commands_share_the_default_gains_and_margin():
    commands = _subparsers()
    defaults = {
        name: p.parse_args(
            ["map1"]
            if name in ("fly", "plan", "check-map")
            else ["course-helix"]
            if name == "track"
            else []
        )
        for name, p in commands.items()
        if name in ("fly", "plan", "track", "check-map")
    }
    assert defaults["fly"].gains == "tuned"
    assert defaults["track"].gains is None and defaults["track"].tune is None  # tuned per flight
    assert defaults["fly"].margin == defaults["plan"].margin == defaults["check-map"].margin
    assert defaults["fly"].margin == MissionConfig.margin


def test_step_progress_draws_a_bar_unless_quiet(monkeypatch, capsys):
    monkeypatch.setattr(common.sys.stderr, "isatty", lambda: True)  # as on a terminal
    monkeypatch.setattr(common, "QUIET", False)
    with common.StepProgress("video", "frame") as on_frame:
        for i in range(2):
            on_frame(i, 3)
        assert on_frame.bar.n == 2 and on_frame.bar.total == 3
        on_frame(2, 3)
        assert on_frame.bar is False  # closed at the last step
    assert "video" in capsys.readouterr().err
    with common.StepProgress("fly", "step") as bar:
        for stage in ("timing", "robust"):
            for i in range(2):
                bar.stage(stage, i, 2)
    err = capsys.readouterr().err
    assert "timing" in err and "robust" in err
    with common.StepProgress("fly", "step") as bar:
        bar.line("plan       8 RRT* planners ...")
        time.sleep(0.7)  # the stage's seconds tick on stderr
        bar.line("           done")
    out, err = capsys.readouterr()
    assert out.splitlines() == ["plan       8 RRT* planners ...", "           done"]
    assert "plan: 00:0" in err
    monkeypatch.setattr(common, "QUIET", True)
    with common.StepProgress("video", "frame") as on_frame:
        on_frame(0, 3)
    assert capsys.readouterr().err == ""
    monkeypatch.setattr(common, "QUIET", False)
    monkeypatch.setattr(common.sys.stderr, "isatty", lambda: False)  # piped: no bars either
    with common.StepProgress("plan", "step") as bar:
        bar.line("plan       ...")
        bar(0, 2)
    assert capsys.readouterr().err == ""


# ----------------------------------------------------------------------------- the fast start


def _in_a_fresh_interpreter(code: str) -> str:
    """What `code` printed (stdout, then stderr) run by a new Python: for what a process imports
    or keeps from its start, which this one has long passed."""
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    return done.stdout + done.stderr


def _imported_by(argv, modules) -> list[str]:
    """Which of `modules` `p2a argv` imports, run by a fresh interpreter (as a user runs it)."""
    code = (
        "import sys\n"
        "from p2a_jax.cli import main\n"
        "try:\n"
        f"    main({argv!r})\n"
        "except SystemExit:\n"
        "    pass\n"
        f"print('IMPORTED', [m for m in {tuple(modules)!r} if m in sys.modules])\n"
    )
    out = _in_a_fresh_interpreter(code)
    line = next((ln for ln in out.splitlines() if ln.startswith("IMPORTED ")), None)
    assert line is not None, out
    return ast.literal_eval(line.removeprefix("IMPORTED "))


@pytest.mark.parametrize(
    "argv",
    [
        ["--version"],
        ["--help"],
        ["maps"],
        [],
        ["check-map", "map1"],
        ["check-map", "nothere"],
        ["fly", "--help"],
        ["tune", "--help"],
        ["sweep", "gains", "--help"],
        ["plan"],
        ["fly", "--planners", "0"],
        ["tune", "--steps", "x"],
        ["sweep", "gains", "ref.csv", "--grid", "nogain=1"],
        ["make-forest", "--trees", "0"],
        ["fly", "no-such-map"],
        ["sweep", "seeds", "no-such-map"],
        ["plan", "map1", "--start", "1", "1", "1"],
        ["track", "no-such.csv"],
        ["fly", "--gains", "no-such.json"],
        ["tune", "--init", "no-such.json"],
        ["tune", "--references", "no-such-family"],
        ["tune", "--references", "helix", "--validation", "no-such.csv"],
        ["tune", "--references", "envelope", "line"],
        ["tune", "--schedule", "speed", "0", "x"],
    ],
)
def test_the_light_answers_import_no_numeric_code(argv):
    """--version, --help, every command's --help, `maps`, `check-map` (a map or an error), a
    missing command, every usage error, a missing map, a missing gains or reference file and
    half a problem are answered before JAX, numpy's heavy users or matplotlib load (a fresh
    interpreter; what it imported is the check)."""
    heavy = ("jax", "jaxlib", "matplotlib", "optax", "p2a_jax.world.model")
    assert _imported_by(argv, heavy) == []


@pytest.mark.parametrize(
    "argv",
    [
        ["--version"],
        ["--help"],
        ["fly", "--help"],
        ["sweep", "gains", "--help"],
        ["plan"],
        ["maps"],
    ],
)
def test_help_version_and_usage_errors_import_not_even_numpy(argv):
    """The answers that read no file (--version, --help, a usage error) and `p2a maps` import no
    numpy either: the map reader's arrays and the sweep's grid parser bring it only where they
    run."""
    assert _imported_by(argv, ("numpy",)) == []


def test_a_malformed_map_is_refused_before_jax_with_the_readers_message(tmp_path, capsys):
    """The command's own map reader's one-line error (file and line), exit status 2, before any
    work: nothing is written at --out."""
    bad = tmp_path / "bad.txt"
    bad.write_text("boundary 0 0 0 10 10 5\nblock 1 1 1 2 2 x 0 0 0\n")
    with pytest.raises(MapError) as reader:
        load_map(bad)
    out = tmp_path / "run"
    assert main(["fly", str(bad), "--out", str(out), "-q"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"p2a fly: error: {reader.value}" and ":2:" in err
    assert not out.exists()


def test_a_missing_input_file_is_refused_before_jax_as_its_reader_refuses_it(tmp_path, capsys):
    """A gains or reference file that does not exist: the reader's own one-line error, exit 2;
    the built-in names (the gain presets, course-helix) are not files and pass."""
    missing = str(tmp_path / "none.json")
    with pytest.raises(InputError) as reader:
        io.read_json(missing)
    assert main(["fly", "--gains", missing, "--out", str(tmp_path / "run"), "-q"]) == 2
    assert capsys.readouterr().err.strip() == f"p2a fly: error: {reader.value}"
    assert not (tmp_path / "run").exists()
    assert set(io.GAIN_PRESETS) == set(GAIN_PRESET_NAMES)
    for argv in (["track", "course-helix", "--gains", "report"], ["fly", "--gains", "tuned"]):
        check_inputs(build_parser().parse_args(argv))  # raises nothing


def test_tune_reference_and_schedule_mistakes_are_refused_before_jax_in_the_jobs_words(tmp_path):
    """`p2a tune`'s --references, --validation and --schedule are checked before JAX with the
    messages of the code that reads them (build_references, the CSV reader, ScheduleConfig);
    what the job accepts passes."""
    from p2a_jax import tuning
    from p2a_jax.tuning.config import unknown_reference

    def refused(*argv) -> str:
        with pytest.raises(InputError) as caught:
            check_inputs(build_parser().parse_args(["tune", *argv]))
        return str(caught.value)

    with pytest.raises(InputError) as family:
        tuning.build_references(["no-such-family"])
    assert refused("--references", "line", "no-such-family") == str(family.value)
    assert refused("--references", "line", "--validation", "envelope") == str(
        unknown_reference("envelope")
    )
    missing = str(tmp_path / "none.csv")
    with pytest.raises(InputError) as reader:
        io.read_course_csv(missing)
    assert refused("--references", "helix", "--validation", missing) == str(reader.value)
    assert "stands alone" in refused("--references", "envelope", "line")
    assert "--validation goes with named --references" in refused("--validation", "line")
    with pytest.raises(InputError) as order:
        tuning.ScheduleConfig(variable="tilt", knots=(1.0, 0.0))
    assert refused("--schedule", "tilt", "1", "0") == str(order.value)
    assert refused("--schedule", "tilt", "0", "x") == "--schedule knots 0 x must be numbers"
    assert "schedule variable 'wobble'" in refused("--schedule", "wobble", "0", "1")
    course = tmp_path / "course.csv"
    course.write_text("x\n")  # only its existence is checked before JAX
    for argv in (
        [],
        ["--references", "helix", "line", "--validation", "spline", str(course)],
        ["--schedule", "none"],
        ["--schedule", "speed", "0", "2.5", "--no-soft-cap"],
    ):
        check_inputs(build_parser().parse_args(["tune", *argv]))  # raises nothing


def test_every_parser_default_is_its_settings_default():
    """The parsers read their defaults from the settings modules (no copies): each default that
    names a setting is that setting's default."""
    from p2a_jax import mission, tuning

    def default(argv, dest):
        return vars(build_parser().parse_args(argv))[dest]

    config = mission.MissionConfig()
    assert default(["fly"], "iterations") == config.iterations
    assert default(["fly"], "margin") == config.margin
    assert default(["fly"], "lead") == list(config.feedforward_leads)
    assert default(["fly"], "time_budget") == config.time_budget_s
    assert default(["track", "r.csv"], "lead") == tuning.FlightConfig().feedforward_lead
    objective = tuning.ObjectiveConfig()
    assert default(["tune"], "horizon") == objective.horizon
    assert default(["tune"], "window") == objective.window
    assert default(["tune"], "recovery_radius") == tuning.RefineConfig().recovery_radius


def test_maps_lists_what_the_map_reader_reads(capsys):
    assert light.list_maps() == 0
    lines = capsys.readouterr().out.splitlines()
    for name, line in zip(builtin.map_names(), lines, strict=False):
        world = load_map(builtin.map_path(name))
        size = np.asarray(world.upper) - np.asarray(world.lower)
        assert line.startswith(f"{name:8s} {size[0]:g} x {size[1]:g} x {size[2]:g} m, ")
        assert f"{world.num_blocks:3d} blocks" in line
    assert len(lines) == len(builtin.map_names()) + 1


def test_plan_steering_report_keeps_edges_short_and_connect_joins_long_ones(capsys, tmp_path):
    """`--steering report` is the report's RRT* (every raw-path edge at most eta = 1.5 m); the
    default connects samples in sight, so its raw path has longer edges. Both are recorded."""
    small = ["--planners", "4", "--iterations", "800", "--time-budget", "0", "-q"]
    longest = {}
    for steering in ("report", "connect"):
        out = tmp_path / steering
        code, _, err = run(capsys, "plan", "map3", "--steering", steering, "--out", out, *small)
        assert code == 0, err
        record = io.read_json(out / "path.json")
        assert record["steering"] == steering and record["solved_planners"] >= 1
        raw = np.asarray(record["raw_path"])
        longest[steering] = float(np.linalg.norm(np.diff(raw, axis=0), axis=1).max())
    assert longest["report"] <= 1.5 + 1e-5
    assert longest["connect"] > 1.5
    code, _, err = run(capsys, "plan", "window", "--steering", "straight", "--out", tmp_path / "x")
    assert code == 2 and "--steering" in err


def test_the_program_settles_its_heap_once_the_command_module_is_imported(tmp_path):
    """The `p2a` program's path (prefetch) imports the command's module, then freezes the heap
    (gc.freeze) before the command runs; a call from a script or a test (no prefetch) freezes
    nothing, so it never pins its caller's garbage. A fresh interpreter: a freeze is for good."""
    out = str(tmp_path / "out")
    code = (
        "import gc, sys\n"
        "from p2a_jax.cli import app, build_parser\n"
        f"args = build_parser().parse_args(['plan', 'window', '--out', {out!r}])\n"
        "module, seen = args.func.module, []\n"
        "def func(a):\n"
        "    seen.append((gc.get_freeze_count() > 0, module in sys.modules))\n"
        "    return 0\n"
        "args.func = func\n"
        "func.module = module\n"
        "app.enable_compilation_cache = lambda command=None, variant=None: None\n"
        "assert app.run(args) == 0\n"
        "assert app.run(args, prefetch=True) == 0\n"
        "print('SEEN', seen)\n"
    )
    assert "SEEN [(False, False), (True, True)]" in _in_a_fresh_interpreter(code)


def test_only_commands_that_never_join_a_cluster_prefetch(monkeypatch, tmp_path):
    """The `p2a` program loads a command's executables in the background, which starts JAX's
    backends; a sweep may join a JAX cluster, which must start them itself."""
    from p2a_jax.cli import app

    asked = []
    monkeypatch.setattr(
        app,
        "enable_compilation_cache",
        lambda command=None, variant=None: asked.append(command),
    )
    for argv in (["fly", "no-such-map"], ["sweep", "seeds", "no-such-map"]):
        args = build_parser().parse_args([*argv, "--out", str(tmp_path / argv[0])])
        assert app.run(args, prefetch=True) == 2
    assert asked == ["fly", None]
