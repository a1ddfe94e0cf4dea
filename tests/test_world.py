"""world.py: parsing, refusals with file:line, round trip, inflation on hand-worked cases."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from p2a_jax.errors import MapError
from p2a_jax.world import builtin
from p2a_jax.world.mapfile import dump_map, load_map, parse_map
from p2a_jax.world.maptext import map_extent, parse_map_data
from p2a_jax.world.model import DEFAULT_COLOR, inflate, inflate_fraction, make_world, near_blocks

GOOD = """# a comment
block 1 1 1 2 2 2 255 0 0

block 1.5 1.5 0 3 3 1   # overlaps the first, no colour
boundary 0 0 0 10 10 5
"""


def test_parse_comments_blank_lines_any_order_and_default_colour():
    w = parse_map(GOOD, "good.txt")
    np.testing.assert_array_equal(w.boundary, [0, 0, 0, 10, 10, 5])
    np.testing.assert_array_equal(w.blocks, [[1, 1, 1, 2, 2, 2], [1.5, 1.5, 0, 3, 3, 1]])
    np.testing.assert_array_equal(w.colors, [[255, 0, 0], list(DEFAULT_COLOR)])
    assert w.num_blocks == 2


def test_boundary_only_map_has_no_blocks():
    w = parse_map("boundary 0 0 0 1 1 1\n")
    assert w.blocks.shape == (0, 6) and w.colors.shape == (0, 3)


@pytest.mark.parametrize(
    "text, line, words",
    [
        ("", None, "empty map"),
        ("# only a comment\n\n", None, "empty map"),
        ("block 0 0 0 1 1 1\n", None, "no 'boundary'"),
        ("boundary 0 0 0 9 9 9\nboundary 0 0 0 9 9 9\n", 2, "second 'boundary' (first on line 1)"),
        ("boundary 0 0 0 9 9\n", 1, "needs 6 numbers"),
        ("boundary 0 0 0 9 9 9\nblock 0 0 0 1 1 1 2\n", 2, "needs 6 numbers"),
        ("boundary 0 0 0 9 9 9\n\nblock 0 0 0 1 one 1\n", 3, "'one' in 'block' is not a number"),
        ("boundary 0 0 0 9 nan 9\n", 1, "not finite"),
        ("boundary 0 0 0 9 9 9\nblock 0 0 0 inf 1 1\n", 2, "not finite"),
        ("boundary 0 0 0 9 9 9\nblock 0 2 0 1 2 1\n", 2, "ymin 2 >= ymax 2"),
        ("boundary 5 0 0 1 9 9\n", 1, "xmin 5 >= xmax 1"),
        ("boundary 0 0 0 9 9 9\nblock 0 0 0 1 1 1 0 256 0\n", 2, "outside 0-255"),
        ("boundary 0 0 0 9 9 9\nblock 0 0 0 1 1 1 -1 0 0\n", 2, "outside 0-255"),
        ("boundary 0 0 0 9 9 9\ncube 0 0 0 1 1 1\n", 2, "unknown keyword 'cube'"),
        ("boundary 0 0 0 9 9 9\nblock 0 0 0 1 1 1\x00\n", 2, "NUL"),
    ],
)
def test_refusals_name_the_line_and_the_fix(text, line, words):
    with pytest.raises(MapError) as info:
        parse_map(text, "m.txt")
    err = info.value
    assert err.line == line
    assert words in str(err)
    assert str(err).startswith("m.txt:" if line is None else f"m.txt:{line}:")
    # The numpy-free listing refuses the same text with the same message.
    with pytest.raises(MapError) as listed:
        map_extent(text, "m.txt")
    assert str(listed.value) == str(err)


def test_the_extent_is_the_parsed_maps_boundary_and_block_count():
    for text in [GOOD, "\ufeffboundary 0 0 0 1 1 1\n"] + [
        builtin.map_path(name).read_text() for name in builtin.map_names()
    ]:
        data = parse_map_data(text)
        extent = map_extent(text)
        assert extent.boundary == tuple(data.boundary.tolist())
        assert extent.blocks == len(data.blocks)


def test_load_map_refuses_missing_files_directories_and_binary(tmp_path):
    with pytest.raises(MapError, match="no such file"):
        load_map(tmp_path / "absent.txt")
    with pytest.raises(MapError, match="is a directory"):
        load_map(tmp_path)
    binary = tmp_path / "bin.txt"
    binary.write_bytes(b"boundary 0 0 0 1 1 1\n\xff\xfe\x00garbage")
    with pytest.raises(MapError, match=r"bin\.txt:2: bytes that are not UTF-8"):
        load_map(binary)


def test_load_map_names_the_file(tmp_path):
    path = tmp_path / "bad.txt"
    path.write_text("boundary 0 0 0 1 1 1\nblock 0 0 0 1 1\n")
    with pytest.raises(MapError, match=r"bad\.txt:2: 'block' needs 6 numbers"):
        load_map(path)


def test_every_course_map_parses(builtin_maps):
    files = sorted(builtin_maps.glob("map*.txt"))
    assert len(files) >= 4
    expected_blocks = {"map1.txt": 8, "map2.txt": 2, "map3.txt": 7, "map4.txt": 2}
    for path in files:
        w = load_map(path)
        if path.name in expected_blocks:
            assert w.num_blocks == expected_blocks[path.name], path.name
    np.testing.assert_array_equal(
        load_map(builtin_maps / "map1.txt").boundary, [0, -5, 0, 10, 20, 6]
    )


_coord = st.floats(-50, 50, allow_nan=False, width=32)


@st.composite
def worlds(draw):
    lo = np.array([draw(_coord) for _ in range(3)], np.float32)
    size = np.array([draw(st.floats(0.0625, 30, width=32)) for _ in range(3)], np.float32)
    n = draw(st.integers(0, 5))
    blocks, colors = [], []
    for _ in range(n):
        a = np.array([draw(_coord) for _ in range(3)], np.float32)
        d = np.array([draw(st.floats(0.0625, 10, width=32)) for _ in range(3)], np.float32)
        blocks.append(np.concatenate([a, a + d]))
        colors.append([draw(st.integers(0, 255)) for _ in range(3)])
    hi = lo + size
    if np.any(hi <= lo) or any(np.any(b[3:] <= b[:3]) for b in blocks):
        # float32 addition can round a tiny size away; such a world is not valid input
        from hypothesis import assume

        assume(False)
    return make_world(np.concatenate([lo, hi]), blocks, colors if colors else None)


@settings(max_examples=60, deadline=None)
@given(worlds())
def test_dump_parse_round_trip_is_exact(world):
    back = parse_map(dump_map(world, comment="round trip\nsecond line"))
    np.testing.assert_array_equal(back.boundary, world.boundary)
    np.testing.assert_array_equal(back.blocks, world.blocks)
    np.testing.assert_array_equal(back.colors, world.colors)


def test_inflate_hand_worked():
    w = make_world([0, 0, 0, 10, 10, 5], [[1, 1, 1, 2, 2, 2]])
    c = inflate(w)
    np.testing.assert_allclose(c.blocks, [[0.85, 0.85, 0.75, 2.15, 2.15, 2.25]], rtol=0, atol=1e-6)
    np.testing.assert_allclose(c.boundary, [0.15, 0.15, 0.25, 9.85, 9.85, 4.75], atol=1e-6)
    c = inflate(w, half_extents=(0.5, 0.25, 0.0), margin=0.25)
    np.testing.assert_allclose(c.blocks, [[0.25, 0.5, 0.75, 2.75, 2.5, 2.25]], atol=1e-6)
    np.testing.assert_allclose(c.boundary, [0.75, 0.5, 0.25, 9.25, 9.5, 4.75], atol=1e-6)
    np.testing.assert_array_equal(c.colors, w.colors)


def test_inflate_fraction_is_the_reports_rule_clamped_to_the_boundary():
    # map1's first block: x spans the whole map (clamped), y 2-2.5 grows 0.05, z 0-1.5 grows 0.15
    w = make_world([0, -5, 0, 10, 20, 6], [[0, 2, 0, 10, 2.5, 1.5], [3, 0, 2.4, 7, 0.5, 4.5]])
    c = inflate_fraction(w, 0.1)
    np.testing.assert_allclose(
        c.blocks, [[0, 1.95, 0, 10, 2.55, 1.65], [2.6, -0.05, 2.19, 7.4, 0.55, 4.71]], atol=1e-6
    )
    np.testing.assert_array_equal(c.boundary, w.boundary)


@settings(max_examples=200, deadline=None)
@given(
    st.lists(st.integers(-8, 8), min_size=3, max_size=3),
    st.lists(st.integers(-8, 8), min_size=3, max_size=3),
    st.lists(st.integers(1, 6), min_size=3, max_size=3),
)
def test_inflated_point_test_equals_robot_box_overlap(p, lo, size):
    """The robot cuboid centred on p touches the closed block iff p is in the closed inflated block
    (brute force box-box overlap, coordinates on a 1/4 m grid so contacts are exact)."""
    p = np.asarray(p) / 4
    lo = np.asarray(lo) / 4
    hi = lo + np.asarray(size) / 4
    half = np.array([0.25, 0.25, 0.5])
    robot_lo, robot_hi = p - half, p + half
    overlap = bool(np.all(robot_lo <= hi) and np.all(lo <= robot_hi))
    c = inflate(make_world([-10, -10, -10, 10, 10, 10], [np.concatenate([lo, hi])]), half)
    b = np.asarray(c.blocks[0])
    inside = bool(np.all(b[:3] <= p) and np.all(p <= b[3:]))
    assert inside == overlap


def test_pad_blocks_changes_no_answer_inside_the_boundary():
    from p2a_jax.world.geometry import clearance, points_free, segments_free
    from p2a_jax.world.model import pad_blocks

    w = make_world([0, 0, 0, 4, 4, 4], [[1, 1, 1, 2, 2, 2]], [[10, 20, 30]])
    padded = pad_blocks(w, 8)
    assert padded.blocks.shape == (8, 6) and padded.colors.shape == (8, 3)
    np.testing.assert_array_equal(padded.blocks[0], w.blocks[0])
    rng = np.random.default_rng(0)
    a = rng.uniform(-1, 5, (200, 3)).astype(np.float32)
    b = rng.uniform(-1, 5, (200, 3)).astype(np.float32)
    np.testing.assert_array_equal(points_free(a, padded), points_free(a, w))
    np.testing.assert_array_equal(segments_free(a, b, padded), segments_free(a, b, w))
    inside = np.all((a > 0) & (a < 4), axis=1)
    np.testing.assert_allclose(clearance(a, padded)[inside], clearance(a, w)[inside])
    with pytest.raises(ValueError):
        pad_blocks(padded, 4)


def test_pad_blocks_on_the_host_equals_it_traced(lowerings):
    """The host path (numpy) and the traced path (jax.numpy) give the same bits, and the host
    path lowers no program."""
    from p2a_jax.world.model import pad_blocks

    w = make_world([-1.5, 0, 0.25, 4, 7.3, 4], [[1, 1, 1, 2, 2, 2], [0, 3, 0, 1, 4, 3]])
    traced = jax.jit(pad_blocks, static_argnums=1)(w, 16)
    jax.clear_caches()  # nothing served from this process's caches: what runs here lowers
    lowerings.clear()
    host = pad_blocks(w, 16)
    assert lowerings == []
    assert isinstance(host.blocks, jax.Array) and host.blocks.dtype == jnp.float32
    for a, b in zip(jax.tree.leaves(host), jax.tree.leaves(traced), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_near_blocks_keeps_exactly_the_blocks_within_reach():
    """Against a brute-force distance from each block to each point."""
    rng = np.random.default_rng(0)
    lo = rng.uniform(0, 9, (40, 3))
    blocks = np.concatenate([lo, lo + rng.uniform(0.1, 1.0, (40, 3))], axis=1)
    text = "boundary 0 0 0 10 10 10\n" + "".join(
        "block " + " ".join(f"{v:.3f}" for v in b) + " 0 0 0\n" for b in blocks
    )
    world = parse_map(text)
    points = rng.uniform(0, 10, (25, 3)).astype(np.float32)
    reach = 1.5
    near = near_blocks(world, points, reach)
    b = np.asarray(world.blocks)
    want = [
        i
        for i in range(len(b))
        if min(np.linalg.norm(np.clip(q, b[i, :3], b[i, 3:]) - q) for q in points) <= reach
    ]
    np.testing.assert_array_equal(np.asarray(near.blocks), b[want])
    np.testing.assert_array_equal(np.asarray(near.boundary), np.asarray(world.boundary))
