"""blender.py: the scene script compiles, carries the data, and (where bpy is available) builds and
saves the scene headless. bpy lives in its own environment: `make bpy-env` makes .venv-bpy, or point
P2A_BPY_PYTHON at any Python that imports bpy."""

from __future__ import annotations

import importlib.util
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from p2a_jax.output.blender import scene_script
from p2a_jax.world.mapfile import load_map
from p2a_jax.world.model import inflate

REPO = Path(__file__).resolve().parent.parent


def _bpy_python() -> str | None:
    if os.environ.get("P2A_BPY_PYTHON"):
        return os.environ["P2A_BPY_PYTHON"]
    if (REPO / ".venv-bpy" / "bin" / "python").exists():
        return str(REPO / ".venv-bpy" / "bin" / "python")
    if importlib.util.find_spec("bpy") is not None:
        return sys.executable
    return None


@pytest.fixture(scope="module")
def script(project_maps):
    world = load_map(project_maps / "window.txt")
    path = np.array([[1.5, 2, 1], [3, 2, 2.4], [6, 4, 2.45], [10.5, 6, 4]])
    flown = np.linspace(path[0], path[-1], 40)
    quat = np.tile([1.0, 0, 0, 0], (40, 1))
    edges = np.stack([path[:-1], path[1:]], axis=1)
    return world, scene_script(world, inflate(world), path, edges, flown, quat, fps=20)


def test_script_compiles_and_embeds_the_scene(script):
    world, source = script
    compile(source, "scene_blender.py", "exec")
    data = json.loads(re.search(r'json.loads\(r"""(.*)"""\)', source, re.S).group(1))
    np.testing.assert_allclose(data["blocks"], np.asarray(world.blocks), atol=1e-6)
    assert len(data["inflated"]) == world.num_blocks
    assert len(data["flown"]) == len(data["quat_wxyz"]) == 40
    assert data["path"][0] == [1.5, 2, 1] and data["fps"] == 20
    assert "primitive_cube_add" in source and "camera_top" in source and "camera_oblique" in source


def _run_scene(source: str, folder, *argv) -> subprocess.CompletedProcess:
    """The scene script `source` run with a Python that has bpy (the test skipped without one),
    in `folder`, with `argv`; it must succeed."""
    python = _bpy_python()
    if python is None:
        pytest.skip("no Python with bpy (make bpy-env, or set P2A_BPY_PYTHON)")
    path = folder / "scene_blender.py"
    path.write_text(source)
    done = subprocess.run(
        [python, str(path), *argv], capture_output=True, text=True, timeout=300, cwd=folder
    )
    assert done.returncode == 0, done.stderr[-2000:]
    return done


def test_script_builds_the_scene_in_blender(script, tmp_path):
    blend = tmp_path / "scene.blend"
    done = _run_scene(script[1], tmp_path, "--save", str(blend))
    assert "p2a scene: 5 blocks, 40 keyframes" in done.stdout
    assert blend.stat().st_size > 10_000


def _hsv(rgb) -> np.ndarray:
    import matplotlib.colors

    return matplotlib.colors.rgb_to_hsv(np.clip(np.asarray(rgb, np.float64), 0, 1))


@pytest.mark.parametrize("camera", ["oblique", "top"])
def test_a_rendered_still_shows_the_map_in_its_colours(script, tmp_path, camera):
    """A small still of each camera: not blank (its pixels vary), and the map's two block colours
    there, the path's red too: pixels of each colour's hue (within 10 degrees) and of half to 1.5
    times its saturation (the studio light shades a face's brightness and lifts its grey, not its
    hue; the band keeps the saturated red path from passing for the pale red pillar)."""
    import matplotlib.image

    world, source = script
    still = tmp_path / "still.png"
    _run_scene(
        source, tmp_path, "--render", str(still), "--camera", camera, "--resolution", "320", "180"
    )
    image = matplotlib.image.imread(still)[..., :3]
    assert image.shape == (180, 320, 3)
    assert image.std() > 0.05
    pixels = _hsv(image).reshape(-1, 3)
    colours = {tuple(c) for c in np.asarray(world.colors).tolist()} | {(230.0, 13.0, 13.0)}
    for rgb in colours:
        hue, sat, _ = _hsv(np.asarray(rgb) / 255)
        turn = np.abs(pixels[:, 0] - hue)
        saturated = (pixels[:, 1] >= 0.5 * sat) & (pixels[:, 1] <= 1.5 * sat + 0.05)
        near = (np.minimum(turn, 1 - turn) < 10 / 360) & saturated
        near &= pixels[:, 2] > 0.15
        assert near.sum() >= 5, (rgb, camera)
