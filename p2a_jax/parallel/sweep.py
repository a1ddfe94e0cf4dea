"""Batched sweeps over gains x references x seeds (and planner seeds), sharded over all JAX devices.

`sharded_map(fn, inputs, chunk, mesh)` is the engine: it flies a pure function over the leading
axis of `inputs` in chunks of `chunk` items (memory stays bounded whatever the sweep size), each
chunk placed with a NamedSharding on a one-axis "batch" mesh over `jax.devices()`, so every device
runs its share of the chunk. The result equals the unsharded map item for item (the tests check it
with 4 host devices); only the index arrays are sharded, the tables they index (gains, scenarios)
are replicated constants.

`sweep_gains` flies the product of G gain settings, R scenarios and S seeds (conditions drawn from
each seed, the same for every gain setting: common random numbers) and returns a `Table` of one
row per flight (io.write_table_files writes it as CSV and JSON).
"""

from __future__ import annotations

import dataclasses
import itertools

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from p2a_jax import tuning
from p2a_jax.errors import InputError
from p2a_jax.flight import control, rollout
from p2a_jax.flight.config import FlightConfig
from p2a_jax.runtime.devices import AXIS, make_mesh
from p2a_jax.tuning.config import ObjectiveConfig


def sharded_map(
    fn,
    inputs,
    chunk: int = 1024,
    mesh: Mesh | None = None,
    vectorized=False,
    compiler_options=None,
):
    """Map `fn` over the leading axis of `inputs`, chunk by chunk, sharded over the mesh.

    Host-level (the chunk loop); each chunk is one compiled call (compiled once: every chunk has
    the same shape, the last one is padded by repeating item 0 and the padding dropped).

    Args:
      fn: pure; per item (vmapped here) or, with vectorized=True, per chunk (leading axis kept).
      inputs: pytree of arrays with a common leading axis N.
      chunk: items per call, rounded up to a multiple of the device count.
      mesh: default make_mesh().
      vectorized: fn already takes a batch.
      compiler_options: XLA options for the compiled call (e.g. rollout.compiler_options()).

    Returns:
      fn's outputs stacked over the N items, as numpy arrays.
    """
    mesh = make_mesh() if mesh is None else mesh
    leaves = jax.tree.leaves(inputs)
    if not leaves:
        raise InputError("sweep: no inputs")
    n = int(np.shape(leaves[0])[0])
    if n < 1 or any(np.shape(x)[0] != n for x in leaves):
        raise InputError("sweep: inputs need one common, non-empty leading axis")
    if chunk < 1:
        raise InputError(f"sweep: chunk {chunk}; use >= 1")
    devices = mesh.devices.size
    chunk = -(-min(chunk, n) // devices) * devices
    sharding = NamedSharding(mesh, PartitionSpec(AXIS))
    batched = fn if vectorized else jax.vmap(fn)
    call = jax.jit(
        batched, in_shardings=sharding, out_shardings=sharding, compiler_options=compiler_options
    )
    outs = []
    for start in range(0, n, chunk):
        stop = min(start + chunk, n)

        def take(x, start=start, stop=stop):
            x = np.asarray(x)[start:stop]
            if stop - start < chunk:
                x = np.concatenate([x, np.repeat(x[:1], chunk - (stop - start), axis=0)])
            return x

        part = jax.device_put(jax.tree.map(take, inputs), sharding)
        out = call(part)
        outs.append(jax.tree.map(lambda y, k=stop - start: np.asarray(y)[:k], out))
    return jax.tree.map(lambda *ys: np.concatenate(ys), *outs)


# ----------------------------------------------------------------------------- tables


@dataclasses.dataclass(frozen=True)
class Table:
    """A results table (host side): equal-length numeric columns, in order.

    Attributes:
      columns: {name: (R,) array}.
    """

    columns: dict

    @property
    def header(self) -> list[str]:
        return list(self.columns)

    def __len__(self) -> int:
        return len(next(iter(self.columns.values())))

    def matrix(self) -> np.ndarray:
        """(R, C) float64 in header order."""
        return np.stack([np.asarray(v, np.float64) for v in self.columns.values()], axis=1)


# ----------------------------------------------------------------------------- gains


def stack_gains(gains_list) -> control.Gains:
    """A list of Gains -> Gains with a leading (G,) axis."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *gains_list)


def gain_grid(base: control.Gains, axes: dict) -> tuple[control.Gains, np.ndarray]:
    """The cartesian product of values for some gains, the others kept at `base`.

    Args:
      base: the gains not on an axis.
      axes: {name: values} with name a GAIN_NAMES entry (set on all three axes x, y, z) or
        "name.x" / ".y" / ".z" (one axis); values (V_i,) >= 0.

    Returns:
      gains: Gains with a leading (G,) axis, G = prod V_i, the first axis varying slowest.
      coords: (G, A) the values per grid point, in the order of `axes`.
    """
    index = {"x": [0], "y": [1], "z": [2]}
    targets = []
    for key in axes:
        field, _, axis = key.partition(".")
        if field not in control.GAIN_NAMES or (axis and axis not in index):
            raise InputError(
                f"sweep: unknown gain {key!r}; use one of {', '.join(control.GAIN_NAMES)}, "
                "optionally with .x, .y or .z"
            )
        targets.append((control.GAIN_NAMES.index(field), index.get(axis, [0, 1, 2])))
    values = [np.asarray(v, np.float32).reshape(-1) for v in axes.values()]
    coords = np.asarray(list(itertools.product(*values)), np.float32).reshape(-1, len(values))
    stacked = np.repeat(np.asarray(base.stack())[None], len(coords), axis=0)
    for a, (row, cols) in enumerate(targets):
        for c in cols:
            stacked[:, row, c] = coords[:, a]
    return jax.vmap(control.Gains.unstack)(jnp.asarray(stacked)), coords


def sweep_gains(
    gains: control.Gains,
    scenarios: tuning.ScenarioSet,
    seeds,
    flight: FlightConfig = FlightConfig(),
    objective: ObjectiveConfig = ObjectiveConfig(),
    chunk: int = 1024,
    mesh: Mesh | None = None,
    inner=None,
) -> Table:
    """Fly every gain setting (G,) on every scenario (R,) under the conditions of every seed (S,).

    The conditions of (scenario r, seed s) are tuning.sample_conditions(fold_in(key(s), r)), the
    same for every gain setting. Flights run over the scenarios' whole length, forward only.

    Args:
      gains: Gains with a leading (G,) axis (`gain_grid`, `stack_gains`).
      scenarios: tuning.ScenarioSet (R scenarios).
      seeds: (S,) ints.
      flight: the conditions' ranges and the flight's settings.
      objective: the loss weights.
      chunk: flights per compiled call.
      mesh: default all devices.

    Returns:
      Table with one row per flight, G x R x S rows, gain slowest: columns gain, scenario, seed,
      and every tuning.FlightStats field (loss, pos_rmse, ..., diverged, collided, crashed).
    """
    seeds = np.asarray(seeds, np.int64).reshape(-1)
    g_count = int(jax.tree.leaves(gains)[0].shape[0])
    r_count, s_count = len(scenarios), len(seeds)
    steps = scenarios.num_samples
    fly = tuning.make_flight(flight, objective, steps, 0)
    table_gains, table_scen = gains, scenarios.scenarios

    def one(item):
        g, r, seed = item
        pick = lambda x: x[g]  # noqa: E731
        key = jax.random.fold_in(jax.random.key(seed), r)
        cond = tuning.sample_conditions(key, flight, steps)
        scen = jax.tree.map(lambda x: x[r], table_scen)
        return fly(jax.tree.map(pick, table_gains), scen, cond, inner)

    gi, ri, si = np.meshgrid(
        np.arange(g_count), np.arange(r_count), np.arange(s_count), indexing="ij"
    )
    items = (
        gi.reshape(-1).astype(np.int32),
        ri.reshape(-1).astype(np.int32),
        seeds[si.reshape(-1)].astype(np.uint32),
    )
    options = rollout.compiler_options()
    stats = sharded_map(one, items, chunk=chunk, mesh=mesh, compiler_options=options)
    columns = {"gain": items[0], "scenario": items[1], "seed": items[2]}
    for f in dataclasses.fields(stats):
        columns[f.name] = np.asarray(getattr(stats, f.name)).astype(np.float64)
    return Table(columns)


def aggregate(table: Table, by: str = "gain") -> Table:
    """Per value of column `by`: mean pos_rmse and loss, worst pos_rmse, crash rate (numpy)."""
    keys = np.asarray(table.columns[by])
    uniq, inverse = np.unique(keys, return_inverse=True)
    count = np.bincount(inverse)

    def mean(col):
        return np.bincount(inverse, weights=np.asarray(table.columns[col])) / count

    worst = np.full(len(uniq), -np.inf)
    np.maximum.at(worst, inverse, np.asarray(table.columns["pos_rmse"]))
    return Table(
        {
            by: uniq,
            "flights": count,
            "mean_pos_rmse": mean("pos_rmse"),
            "worst_pos_rmse": worst,
            "mean_loss": mean("loss"),
            "crash_rate": mean("crashed"),
        }
    )
