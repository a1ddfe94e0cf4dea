"""broadphase.py: through a grid, test_geometry's exact references (rational separating axes and
containment, hand-worked contacts) still hold, and every kernel answers exactly as the brute-force
kernel does, bit for bit, on random maps of 1000 and 100 000 blocks with coordinates on a binary
grid (so face, edge and corner contacts are exact), under jit and vmap; padded shapes share one
compiled function; check-map and the fast map parser give what they gave before."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_geometry import (  # the exact references and their strategies
    CASES,
    UNIT,
    grid_world,
    ref_point_free,
    ref_segment_free,
    segments_near_blocks,
)

from p2a_jax import mission
from p2a_jax.trajectory import spline
from p2a_jax.world import broadphase, geometry
from p2a_jax.world.mapfile import load_map, parse_map
from p2a_jax.world.maptext import _parse_checked as parse_checked
from p2a_jax.world.maptext import parse_map_data
from p2a_jax.world.model import ROBOT_HALF_EXTENTS, inflate, make_world, pad_blocks

SIZE = 16.0
#: Queries per call everywhere, so the compiled kernels are shared between tests.
N = 3000
_segments_free = jax.jit(geometry.segments_free)
_points_free = jax.jit(geometry.points_free)
_clearance = jax.jit(geometry.clearance)


def grid_blocks(rng, n, size=SIZE, largest=16):
    """(n, 6) boxes with corners on a 1/8 m grid, 1/8 to largest/8 m a side, some reaching past
    the boundary [0, size]^3 (blocks may)."""
    lo = rng.integers(-4, int(size * 8) - 2, (n, 3)) / 8
    return np.concatenate([lo, lo + rng.integers(1, largest + 1, (n, 3)) / 8], axis=1)


def contact_segments(rng, blocks, n, size=SIZE):
    """(a, b) (n, 3) each, on the 1/8 m grid: short segments from block corners, edges and faces
    (exact touching contacts), random short ones, zero-length ones, axis-aligned ones lying in
    face planes, and long ones across the whole map."""
    k = n // 6
    box = blocks[rng.integers(0, blocks.shape[0], n)]
    pick = rng.integers(0, 2, (n, 3))
    corner = np.where(pick == 1, box[:, 3:], box[:, :3])
    # on a corner, then slide along some axes within the face / edge span (still on the grid)
    slide = rng.integers(-12, 13, (n, 3)) / 8 * (rng.random((n, 3)) < 0.4)
    a = corner + slide
    b = a + rng.integers(-12, 13, (n, 3)) / 8
    a[k : 2 * k] = rng.integers(0, int(size * 8), (k, 3)) / 8  # random short
    b[k : 2 * k] = a[k : 2 * k] + rng.integers(-12, 13, (k, 3)) / 8
    b[2 * k : 3 * k] = a[2 * k : 3 * k]  # zero length
    axis = rng.integers(0, 3, k)  # in a face plane: move along one axis only
    b[3 * k : 4 * k] = a[3 * k : 4 * k]
    b[3 * k + np.arange(k), axis] += rng.integers(-24, 25, k) / 8
    a[4 * k : 5 * k] = rng.integers(1, int(size * 8), (k, 3)) / 8  # long, across the map
    b[4 * k : 5 * k] = rng.integers(1, int(size * 8), (k, 3)) / 8
    return a.astype(np.float32), b.astype(np.float32)


def face_points(rng, blocks, n, size=SIZE):
    """(n, 3) points on block faces, edges and corners and at random, on the 1/8 m grid."""
    box = blocks[rng.integers(0, blocks.shape[0], n)]
    t = rng.integers(0, 3, (n, 3))  # 0: lower face, 1: upper face, 2: inside the span
    inner = box[:, :3] + (box[:, 3:] - box[:, :3]) * rng.integers(0, 9, (n, 3)) / 8
    p = np.where(t == 0, box[:, :3], np.where(t == 1, box[:, 3:], inner))
    p[: n // 4] = rng.integers(0, int(size * 8) + 1, (n // 4, 3)) / 8
    return p.astype(np.float32)


def forced_grid(world):
    """A grid on a tiny world, which would not pay: 1 m cells on the 8 m box of test_geometry."""
    grid = broadphase.build_grid(world.blocks, world.boundary, cell=1.0, worthwhile=1.0)
    return broadphase.attach(world, grid)


@settings(max_examples=120, deadline=None)
@given(st.data())
def test_grid_matches_the_exact_references(data):
    """test_geometry's exact-rational references (separating axes, point containment) on its
    contact-rich strategies, through a grid."""
    world = forced_grid(data.draw(grid_world()))
    a, b = data.draw(segments_near_blocks(world))
    got = np.asarray(_segments_free(jnp.float32(a), jnp.float32(b), world))
    blocks, boundary = np.asarray(world.blocks), np.asarray(world.boundary)
    want = [ref_segment_free(p, q, blocks, boundary) for p, q in zip(a, b, strict=True)]
    np.testing.assert_array_equal(got, want)
    got = np.asarray(_points_free(jnp.float32(a), world))
    np.testing.assert_array_equal(got, [ref_point_free(p, blocks, boundary) for p in a])


def test_touching_contacts_through_a_grid():
    world = forced_grid(UNIT)
    assert world.grid is not None
    a = np.asarray([c[0] for c in CASES], np.float32)
    b = np.asarray([c[1] for c in CASES], np.float32)
    want = [c[2] for c in CASES]
    np.testing.assert_array_equal(_segments_free(a, b, world), want)
    np.testing.assert_array_equal(_segments_free(b, a, world), want)


@pytest.fixture(scope="module")
def thousand():
    rng = np.random.default_rng(0)
    world = make_world([0, 0, 0, SIZE, SIZE, SIZE], grid_blocks(rng, 1000))
    # Cells of 0.75 m: many short segments need the 8-piece pass, the long ones 64 pieces.
    gridded = broadphase.with_grid(world, cell=0.75)
    assert gridded.grid is not None
    return world, gridded


def assert_same(world, gridded, a, b, points):
    np.testing.assert_array_equal(
        _segments_free(a, b, gridded), _segments_free(a, b, world), "segments"
    )
    np.testing.assert_array_equal(_points_free(points, gridded), _points_free(points, world))
    np.testing.assert_array_equal(_clearance(points, gridded), _clearance(points, world))


def test_thousand_blocks_equal_brute_force_on_contacts(thousand):
    world, gridded = thousand
    rng = np.random.default_rng(1)
    blocks = np.asarray(world.blocks)
    a, b = contact_segments(rng, blocks, N)
    points = face_points(rng, blocks, N)
    assert_same(world, gridded, a, b, points)
    free = np.asarray(_segments_free(a, b, world))
    assert 0.05 < free.mean() < 0.95  # both answers are common
    # the points past the first quarter lie on or in blocks
    assert not np.asarray(_points_free(points, world))[len(points) // 4 :].any()


def test_random_float_segments_and_points_equal_brute_force(thousand):
    """Off-grid coordinates too: the grid must never drop a block the rounding of the slab test
    could report, and clearance points far from every block go through the wider passes."""
    world, gridded = thousand
    rng = np.random.default_rng(2)
    a = rng.uniform(-1, SIZE + 1, (N, 3)).astype(np.float32)
    b = (a + rng.normal(0, 1.0, (N, 3))).astype(np.float32)
    b[:100] = rng.uniform(0, SIZE, (100, 3))
    a[-10:] = np.nan  # NaN is never free
    assert_same(world, gridded, a, b, a)


def test_capped_clearance_is_the_clearance_up_to_the_rows_room_and_differentiates(thousand):
    """capped_clearance = min(brute-force clearance, the row's room) for points anywhere (near
    blocks, in them, far from them), the room at least 0.45 cells inside the boundary; its
    reverse-mode gradient is finite and equals brute force's where the clearance is below the
    room."""
    world, gridded = thousand
    rng = np.random.default_rng(5)
    blocks = np.asarray(world.blocks)
    points = np.concatenate(
        [face_points(rng, blocks, N // 2), rng.uniform(0.5, SIZE - 0.5, (N // 2, 3))]
    ).astype(np.float32)
    points += rng.normal(0, 0.05, points.shape).astype(np.float32)
    exact = np.asarray(_clearance(points, world))
    _, room = broadphase.centred_rows(jnp.asarray(points), gridded.grid)
    capped = np.asarray(jax.jit(geometry.capped_clearance)(points, gridded))
    np.testing.assert_array_equal(capped, np.minimum(exact, np.asarray(room)))
    inside = np.all((points > 0) & (points < SIZE), axis=1)
    assert inside.mean() > 0.9
    least = broadphase.LEAST_ROOM * float(gridded.grid.cell)
    assert broadphase.LEAST_ROOM == 0.45
    assert np.all(np.asarray(room)[inside] >= least - 1e-5)
    below = exact < np.asarray(room)
    assert 0.2 < below.mean() < 1.0
    grad = jax.jit(jax.grad(lambda p, w: jnp.sum(geometry.capped_clearance(p, w))))
    g_capped = np.asarray(grad(points, gridded))
    g_exact = np.asarray(jax.jit(jax.grad(lambda p: jnp.sum(geometry.clearance(p, world))))(points))
    assert np.isfinite(g_capped).all()
    np.testing.assert_allclose(g_capped[below], g_exact[below], atol=1e-6)


def test_hundred_thousand_blocks(tmp_path):
    rng = np.random.default_rng(3)
    world = make_world([0, 0, 0, 64, 64, 64], grid_blocks(rng, 100_000, 64.0, 10))
    gridded = broadphase.with_grid(world, min_cell=1.5)
    assert gridded.grid is not None
    blocks = np.asarray(world.blocks)
    points = face_points(rng, blocks, N, 64.0)
    a, b = contact_segments(rng, blocks, N, 64.0)
    np.testing.assert_array_equal(_points_free(points, gridded), _points_free(points, world))
    # a tenth of the segments: brute force on 100 000 blocks is the slow side here
    a, b = a[: N // 10], b[: N // 10]
    np.testing.assert_array_equal(_segments_free(a, b, gridded), _segments_free(a, b, world))


def test_vmap_over_worlds_and_batches_equals_brute_force(thousand):
    """Two maps of one bucket, stacked, each with its own batch of segments: the one without long
    segments runs no fallback round of its own, the other some."""
    world, gridded = thousand
    rng = np.random.default_rng(4)
    other = make_world(world.boundary, grid_blocks(rng, 1000))
    worlds = broadphase.match([gridded, broadphase.with_grid(other, cell=0.75)])
    assert broadphase.describe(worlds[0].grid) == broadphase.describe(gridded.grid)  # padded only
    stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *worlds)
    a, b = contact_segments(rng, np.asarray(world.blocks), 2 * N)
    a, b = a.reshape(2, N, 3), b.reshape(2, N, 3)
    b[0] = a[0] + rng.integers(-4, 5, (N, 3)) / 8  # short only
    got = jax.jit(jax.vmap(geometry.segments_free))(a, b, stacked)
    for i, w in enumerate([world, other]):
        np.testing.assert_array_equal(got[i], _segments_free(a[i], b[i], w))


def test_padded_maps_of_one_bucket_share_one_compiled_function():
    rng = np.random.default_rng(5)
    blocks = grid_blocks(rng, 1100)
    a, b = contact_segments(rng, blocks, N)
    fn = jax.jit(lambda a, b, w: geometry.segments_free(a, b, w))
    for n in (900, 1060):  # both padded to 1536 blocks, the grid tables to their buckets
        world = pad_blocks(make_world([0, 0, 0, SIZE, SIZE, SIZE], blocks[:n]), 1536)
        gridded = broadphase.with_grid(world, cell=2.0)
        # (this seed's widest rows, 41 and 48, share the bucket 48)
        assert gridded.grid.cells.shape == (512, 48)
        np.testing.assert_array_equal(fn(a, b, gridded), _segments_free(a, b, world))
    assert fn._cache_size() == 1
    fn(a, b, gridded)
    assert fn._cache_size() == 1


def test_small_maps_get_no_grid_and_the_volume_estimate_is_unchanged(builtin_maps, thousand):
    course = load_map(builtin_maps / "map1.txt")
    assert broadphase.with_grid(course).grid is None
    assert broadphase.inflate(course).grid is None
    world, gridded = thousand
    key = jax.random.key(0)
    frac = jax.jit(geometry.free_volume_fraction, static_argnames="num_samples")
    assert float(frac(world, key, 4096)) == float(frac(gridded, key, 4096))


def test_inflate_reuses_a_grid_that_reaches_and_stays_exact(thousand):
    world, _ = thousand
    reached = broadphase.with_grid(world, cell=0.75, reach=0.5)
    cspace = broadphase.inflate(reached, (0.15, 0.15, 0.25), margin=0.1)
    assert cspace.grid.cells is reached.grid.cells  # reused, not rebuilt
    np.testing.assert_allclose(cspace.grid.reach, [0.25, 0.25, 0.15], atol=1e-6)
    further = broadphase.inflate(cspace, (0.0, 0.0, 0.0), margin=0.3)  # beyond its reach
    assert further.grid is not None and further.grid.cells is not reached.grid.cells
    rng = np.random.default_rng(6)
    a, b = contact_segments(rng, np.asarray(cspace.blocks), N)
    plain = inflate(world, (0.15, 0.15, 0.25), margin=0.1)
    np.testing.assert_array_equal(_segments_free(a, b, cspace), _segments_free(a, b, plain))
    np.testing.assert_array_equal(_clearance(a, cspace), _clearance(a, plain))
    assert broadphase.attach(plain, None).grid is None and inflate(cspace).grid is None


def test_the_free_volume_estimate_is_the_same_through_a_grid(monkeypatch):
    rng = np.random.default_rng(7)
    world = make_world([0, 0, 0, 40, 40, 10], grid_blocks(rng, 2000, 40, 12))
    grown = np.asarray(ROBOT_HALF_EXTENTS) + 0.15
    cspace = broadphase.inflate(broadphase.with_grid(world, reach=grown), margin=0.15)
    assert cspace.grid is not None
    key = jax.random.key(0)
    with_grid = float(geometry.free_volume_fraction(cspace, key, 1 << 14))
    plain = float(geometry.free_volume_fraction(inflate(world, margin=0.15), key, 1 << 14))
    assert with_grid == plain


def test_fast_parser_equals_the_line_by_line_one():
    rng = np.random.default_rng(8)
    lines = ["# a map", "", "boundary 0 0 0 40 40 10  # the box"]
    for i, box in enumerate(grid_blocks(rng, 300, 40, 12)):
        nums = " ".join(repr(float(v)) for v in box)
        color = f" {i % 256} 0 255" if i % 3 else ""
        lines.append(f"block {nums}{color}" + "  # c" * (i % 5 == 0))
    lines.insert(7, "\t  ")
    text = "\n".join(lines) + "\n"
    fast, checked = parse_map_data(text), parse_checked(text, "<string>")
    for field in ("boundary", "blocks", "colors"):
        np.testing.assert_array_equal(getattr(fast, field), getattr(checked, field))
    # an error anywhere still comes from the checked parser, with its line
    bad = text.replace("block", "blok", 1)
    with pytest.raises(Exception, match=r"<string>:4: unknown keyword 'blok'"):
        parse_map(bad)


def test_benchmark_runs_at_small_size(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parent.parent / "experiments"))
    import bench_broadphase

    out = tmp_path / "bench"
    results = bench_broadphase.main(
        [
            "--blocks",
            "300",
            "--segments",
            "256",
            "--points",
            "256",
            "--repeats",
            "1",
            "--check-map-blocks",
            "200",
            "--check-map-runs",
            "1",
            "--out",
            str(out),
        ]
    )
    assert results["rows"][0]["segment"]["equal"] and results["rows"][0]["point"]["equal"]
    assert (out / "bench.json").is_file()
    assert any(line.startswith("blocks     200") for line in results["check_map"]["output"])


def test_spline_certificate_and_flight_check_through_a_grid(monkeypatch):
    """spline.certify with a grid that reaches far enough, and mission.verify_flight (which builds
    one on a large map), answer as they do by brute force."""
    rng = np.random.default_rng(9)
    world = make_world([0, 0, 0, SIZE, SIZE, SIZE], grid_blocks(rng, 300, SIZE, 8))
    reach = np.asarray(ROBOT_HALF_EXTENTS) + 0.1 + 0.05
    gridded = broadphase.with_grid(world, reach=reach)
    assert gridded.grid is not None
    waypoints = jnp.asarray(rng.uniform(1, SIZE - 1, (9, 3)), jnp.float32)
    traj = jax.jit(spline.cubic)(waypoints, jnp.full((8,), 2.0, jnp.float32))
    got = spline.certify(traj, gridded, margin=0.1)
    np.testing.assert_array_equal(got, spline.certify(traj, world, margin=0.1))
    assert 0 < got.sum() < got.size  # some segments certified, some not
    pos = np.asarray(jax.jit(spline.evaluate)(traj, jnp.linspace(0.0, 16.0, 800))[0])
    log = SimpleNamespace(pos=pos[:-1], final=SimpleNamespace(pos=pos[-1]))
    flown = mission.verify_flight(world, log)
    monkeypatch.setattr(broadphase, "MIN_BLOCKS", 10**9)  # brute force
    assert mission.verify_flight(world, log) == flown
