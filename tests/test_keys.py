"""runtime/keys.py: every host-side key derivation gives the keys of the eager jax.random calls it
replaces, with the trace cache on or off, inside a trace or outside, and is one kept program."""

from __future__ import annotations

import subprocess
import sys

import jax
import numpy as np
import pytest

from p2a_jax.runtime import keys, trace_cache


@pytest.fixture(params=[False, True], ids=["plain", "kept"])
def cache(request, tmp_path):
    trace_cache.enable(tmp_path / "traced" if request.param else None)
    yield tmp_path / "traced" if request.param else None
    trace_cache.enable(None)


def _data(key):
    return np.asarray(jax.random.key_data(key))


@pytest.mark.parametrize("seed", [0, 1, 17, 2**31 - 1, 2**31, 2**32 - 1])
@pytest.mark.parametrize("data", [(), (17,), (29, 3), (2**32 - 1,)])
def test_seeded_is_key_then_fold_in(cache, seed, data):
    want = jax.random.key(seed)
    for d in data:
        want = jax.random.fold_in(want, d)
    np.testing.assert_array_equal(_data(keys.seeded(seed, *data)), _data(want))


def test_fold_in_split_and_parts_are_jax_randoms(cache):
    key = jax.random.key(7)
    np.testing.assert_array_equal(_data(keys.fold_in(key, 5)), _data(jax.random.fold_in(key, 5)))
    for num in (2, 5):
        want = _data(jax.random.split(key, num))
        np.testing.assert_array_equal(_data(keys.split(key, num)), want)
        parts = keys.parts(key, num)
        assert len(parts) == num and all(p.shape == () for p in parts)
        np.testing.assert_array_equal(np.stack([_data(p) for p in parts]), want)
        inside = jax.jit(lambda k, n=num: keys.split(k, n))(key)
        np.testing.assert_array_equal(_data(inside), want)


def test_each_derivation_is_kept_once(tmp_path):
    """A fresh process (this one has its programs in memory already) keeps one program per
    derivation, however often it is called."""
    code = (
        "import jax\n"
        "from p2a_jax.runtime import keys, trace_cache\n"
        f"trace_cache.enable({str(tmp_path / 'traced')!r})\n"
        "for _ in range(2):\n"
        "    keys.seeded(3, 17)\n"
        "    keys.parts(jax.random.key(3), 2)\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)
    kept = sorted(p.name.split("-")[0] for p in (tmp_path / "traced").glob("*.jaxexport"))
    assert kept == ["seeded_key", "split_parts"]
