"""cli/drawing.py: figures drawn by the helper process are the files drawing here writes; an error
there is raised here; without a helper, or after it stopped, the figures are drawn here."""

from __future__ import annotations

import numpy as np
import pytest
from matplotlib.image import imread

from p2a_jax.cli import drawing
from p2a_jax.output import plotting

T = np.arange(0.0, 2.0, 0.01)
POS = np.stack([np.sin(T), np.cos(T), 1 + 0 * T], axis=1)
VEL = np.gradient(POS, 0.01, axis=0)


def _tracking(path):
    return plotting.plot_tracking, (T, POS, VEL, POS + 0.01, VEL, path), {"dpi": 40}


@pytest.fixture
def helper():
    drawing.start()
    yield
    drawing.finish(cancel=True)


def test_without_a_helper_a_figure_is_drawn_at_once(tmp_path):
    fn, args, kwargs = _tracking(tmp_path / "here.png")
    drawing.draw(fn, *args, **kwargs)
    assert (tmp_path / "here.png").stat().st_size > 0
    drawing.finish()  # nothing to wait for


def test_the_helper_draws_what_this_process_would(tmp_path, helper):
    assert drawing._pool is not None
    for name in ("a", "b"):
        fn, args, kwargs = _tracking(tmp_path / f"{name}.png")
        drawing.draw(fn, *args, **kwargs)
    drawing.finish()
    assert drawing._pool is None and drawing._pending == []
    fn, args, kwargs = _tracking(tmp_path / "here.png")
    fn(*args, **kwargs)
    here = imread(tmp_path / "here.png")
    np.testing.assert_array_equal(imread(tmp_path / "a.png"), here)
    np.testing.assert_array_equal(imread(tmp_path / "b.png"), here)


def test_an_error_in_the_helper_is_raised_by_finish(tmp_path, helper):
    fn, args, kwargs = _tracking(tmp_path / "bad.jpg")  # a format no figure is saved in
    drawing.draw(fn, *args, **kwargs)
    with pytest.raises(ValueError, match="must end in"):
        drawing.finish()
    assert drawing._pool is None


def test_a_figure_the_stopped_helper_could_not_draw_is_drawn_here(tmp_path, helper):
    for process in drawing._pool._processes.values():
        process.kill()
    fn, args, kwargs = _tracking(tmp_path / "late.png")
    drawing.draw(fn, *args, **kwargs)
    drawing.finish()
    assert (tmp_path / "late.png").stat().st_size > 0


def test_stop_ends_the_helper_at_once_and_later_figures_are_drawn_here(tmp_path, helper):
    processes = list(drawing._pool._processes.values())
    drawing.stop()
    assert drawing._pool is None
    for process in processes:
        process.join(timeout=5)
        assert not process.is_alive()
    fn, args, kwargs = _tracking(tmp_path / "after.png")
    drawing.draw(fn, *args, **kwargs)
    assert (tmp_path / "after.png").stat().st_size > 0


def test_the_helper_draws_a_map_from_boxes_without_importing_jax(tmp_path):
    """A map reaches the helper as plotting.Boxes: drawing it there imports no JAX, and it draws
    the figure its World draws."""
    import pickle
    import subprocess
    import sys

    from p2a_jax.world import builtin
    from p2a_jax.world.mapfile import load_map

    world = load_map(builtin.map_path("map1"))
    boxes = plotting.Boxes.of(world)
    assert boxes.num_blocks == world.num_blocks
    plotting.plot_map(world, tmp_path / "world.png", dpi=40)
    data = tmp_path / "boxes.pkl"
    data.write_bytes(pickle.dumps(boxes))
    code = (
        "import pickle, sys\n"
        "from p2a_jax.cli import drawing\n"
        "drawing._ready()\n"
        "from p2a_jax.output import plotting\n"
        f"boxes = pickle.loads(open({str(data)!r}, 'rb').read())\n"
        f"plotting.plot_map(boxes, {str(tmp_path / 'boxes.png')!r}, dpi=40)\n"
        "print('JAX', 'jax' in sys.modules)\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert "JAX False" in done.stdout, done.stdout + done.stderr
    np.testing.assert_array_equal(imread(tmp_path / "boxes.png"), imread(tmp_path / "world.png"))
