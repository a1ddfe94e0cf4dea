"""The random-search baseline: candidates drawn log-uniformly around a gain set, each flown on
the training scenarios under one fixed set of condition draws (common random numbers) and scored
by the same batch objective the gradient minimises, a chunk of candidates per compiled call."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from p2a_jax.errors import InputError
from p2a_jax.flight import control, rollout
from p2a_jax.flight.config import FlightConfig
from p2a_jax.flight.disturbance import Conditions, draw_conditions
from p2a_jax.tuning.config import ObjectiveConfig
from p2a_jax.tuning.flight import flat_flights, gains_from_stack, make_gains_loss
from p2a_jax.tuning.references import ScenarioSet, cut_to


@dataclasses.dataclass(frozen=True)
class RandomSearchConfig:
    """Static settings of `random_search`.

    Attributes:
      budget: flights to spend (candidates x flights per candidate).
      conditions: conditions per training scenario each candidate is flown under (the same draws
        for every candidate: common random numbers, so candidates are compared on equal terms).
      spread: a positive initial gain g is sampled log-uniformly in [g / spread, g * spread].
      zero_range: (lo, hi), the log-uniform range of a gain that starts at 0.
      chunk: candidates flown per compiled call (bounds memory).
      include_init: candidate 0 is the initial gains (so the result is never worse on the
        objective).
    """

    budget: int = 4096
    conditions: int = 1
    spread: float = 4.0
    zero_range: tuple[float, float] = (1e-3, 1.0)
    chunk: int = 256
    include_init: bool = True

    def __post_init__(self):
        if self.budget < 1 or self.conditions < 1 or self.chunk < 1:
            raise InputError("random search: budget, conditions and chunk must be >= 1")
        lo, hi = self.zero_range
        if not (self.spread >= 1 and 0 < lo <= hi):
            raise InputError("random search: spread must be >= 1 and 0 < zero_range[0] <= [1]")


@dataclasses.dataclass(frozen=True)
class RandomSearchResult:
    """What `random_search` returns (host-side numbers).

    Attributes:
      gains: the candidate with the lowest objective.
      best_objective: its objective.
      candidates: (K, 6, 3) or (K, R, 6, 3) every candidate's gains, in evaluation order.
      objectives: (K,) each candidate's objective.
      best_so_far: (K,) the lowest objective among candidates 0..k.
      rollouts: (K,) flights used after candidate k.
      rollouts_used: K x flights per candidate (<= budget).
      conditions: the (N, C) condition draws every candidate was flown under (score other gains
        on the same objective with `score_candidates`).
      compile_s, run_s: s.
    """

    gains: control.Gains
    best_objective: float
    candidates: np.ndarray
    objectives: np.ndarray
    best_so_far: np.ndarray
    rollouts: np.ndarray
    rollouts_used: int
    conditions: Conditions
    compile_s: float
    run_s: float


def sample_candidates(key, init_gains, num: int, config: RandomSearchConfig):
    """(num, 6, 3) gains ((num, R, 6, 3) rows for a GainSchedule) drawn log-uniformly around
    `init_gains` (see RandomSearchConfig); row 0 is `init_gains` when config.include_init. Pure
    (num static)."""
    g = init_gains.stack()
    lo = jnp.where(g > 0, g / config.spread, config.zero_range[0])
    hi = jnp.where(g > 0, g * config.spread, config.zero_range[1])
    u = jax.random.uniform(key, (num,) + g.shape)
    cand = jnp.exp(jnp.log(lo)[None] + u * (jnp.log(hi) - jnp.log(lo))[None])
    if config.include_init:
        cand = cand.at[0].set(g)
    return cand


def _make_scorer(
    train: ScenarioSet,
    conditions: Conditions,
    flight: FlightConfig,
    objective: ObjectiveConfig,
    inner=None,
    like=None,
    baseline=None,
):
    """(M, ...) gain stacks -> (M,) objective over every training scenario (N,) under the
    given (N, C) conditions, horizon objective.horizon: the batch objective of `flat_flights` (the
    gain margin and the baseline constraint included), which L-BFGS on these conditions
    minimises. Pure (vmapped over candidates)."""
    loss = make_gains_loss(flight, objective, objective.horizon, 0, baseline)
    flat_scen, flat_conds = flat_flights(train.scenarios, conditions)

    def score(stack):
        def one(g):
            return loss(gains_from_stack(g, like), flat_scen, flat_conds, inner)[0]

        return jax.vmap(one)(stack)

    return score


def score_candidates(
    candidates,
    train: ScenarioSet,
    conditions: Conditions,
    flight: FlightConfig = FlightConfig(),
    objective: ObjectiveConfig = ObjectiveConfig(),
    inner=None,
    like=None,
    baseline=None,
) -> np.ndarray:
    """(M,) the random-search objective of (M, 6, 3) gain stacks ((M, R, 6, 3) schedule rows with
    `like`'s knots): every training scenario flown under `conditions` (e.g.
    RandomSearchResult.conditions), so gains found any other way can be compared with the
    search's on its own terms. Host-level (one compiled call)."""
    train = cut_to(train, objective.horizon)
    baseline = control.Gains.report() if baseline is None else baseline
    scorer = _make_scorer(train, conditions, flight, objective, inner, like, baseline)
    values = jax.jit(scorer, compiler_options=rollout.compiler_options())(jnp.asarray(candidates))
    return np.where(np.isfinite(values), np.asarray(values), np.inf)


def random_search(
    train: ScenarioSet,
    init_gains: control.Gains,
    key,
    flight: FlightConfig = FlightConfig(),
    objective: ObjectiveConfig = ObjectiveConfig(),
    config: RandomSearchConfig = RandomSearchConfig(),
    inner=None,
    on_chunk: Callable[[int, int], None] | None = None,
    baseline=None,
) -> RandomSearchResult:
    """Random search over the 18 gains at a fixed flight budget: K = budget // (N x conditions)
    candidates, each flown over every training scenario (N) under the same `conditions` draws per
    scenario, scored by the tuning objective (objective.loss over the N x C flights, horizon
    objective.horizon), `config.chunk` candidates per vmapped call. Host-level loop; `on_chunk`
    is called with (chunks done, chunks) for a progress display.
    """
    train = cut_to(train, objective.horizon)
    per = len(train) * config.conditions
    num = config.budget // per
    if num < 1:
        raise InputError(
            f"random search: budget {config.budget} is below one candidate's {per} flights"
        )
    k_cand, k_cond = jax.random.split(key)
    cand = sample_candidates(k_cand, init_gains, num, config)
    shape = (len(train), config.conditions)
    conds = draw_conditions(k_cond, flight, shape, objective.horizon)
    like = init_gains if isinstance(init_gains, control.GainSchedule) else None
    baseline = control.Gains.report() if baseline is None else baseline
    score = _make_scorer(train, conds, flight, objective, inner, like, baseline)

    chunk = min(config.chunk, num)
    padded = -(-num // chunk) * chunk
    cand_p = jnp.concatenate([cand, jnp.broadcast_to(cand[:1], (padded - num,) + cand.shape[1:])])
    t0 = time.perf_counter()
    options = rollout.compiler_options()
    score_c = jax.jit(score, compiler_options=options).lower(cand_p[:chunk]).compile()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    starts = range(0, padded, chunk)
    values = []
    for done, i in enumerate(starts, start=1):
        values.append(np.asarray(score_c(cand_p[i : i + chunk])))
        if on_chunk is not None:
            on_chunk(done, len(starts))
    values = np.concatenate(values)[:num]
    run_s = time.perf_counter() - t0
    values = np.where(np.isfinite(values), values, np.inf)
    best = int(np.argmin(values))
    return RandomSearchResult(
        gains=gains_from_stack(cand[best], like),
        best_objective=float(values[best]),
        candidates=np.asarray(cand),
        objectives=values,
        best_so_far=np.minimum.accumulate(values),
        rollouts=per * np.arange(1, num + 1),
        rollouts_used=num * per,
        conditions=conds,
        compile_s=compile_s,
        run_s=run_s,
    )
