"""Swarm optimisers: ALSSA (paper eq. 30-33), SSA (Mirjalili 2017, eq. 26-29), a
corrected ALSSA variant of ours, and a random-search baseline.

evosax/optax style: every algorithm is a :class:`Strategy` of pure functions

    state = strategy.init(key, lower, upper, params)
    candidates, state = strategy.ask(state, params)        # (N, D)
    state = strategy.tell(state, candidates, fitness, params)  # fitness (N,)

over a :class:`SwarmState` pytree; all of them are jittable and work under
``lax.while_loop`` and ``vmap``.  Internally everything is a flat vector of length D;
:func:`flat_bounds` ravels pytree bounds (``jax.flatten_util.ravel_pytree``) and
returns the ``unravel`` function to map a flat solution back to the pytree.
:func:`minimize` runs the whole ask -> evaluate -> tell loop as one ``lax.while_loop`` (which a
host ``stop`` flag can end early); the batched search is ``vmap`` of it.  CMA-ES, PSO and DE
from evosax come through the same interface (:mod:`alssa_jax.evosax_strategies`).

Iteration convention (as in Mirjalili's reference SSA code): ``T =
params.num_iterations`` iterations means T swarm evaluations in total.
Iteration ``t = 0`` evaluates the initial uniform population (eq. 26); each
iteration ``t = 1 .. T-1`` moves the swarm with the food source found so far,
and the time-dependent coefficients w(t) (eq. 30), c1(t) (eq. 28) and r(t)
(eq. 33) use this ``t`` and ``T``.  (Mirjalili's MATLAB loop counter is
``l = t + 1``, i.e. his c1 is evaluated one step later; we follow the 0-based
``t`` so that ``t/T`` stays in [0, 1).)

Failed evaluations: a NaN fitness is treated as +inf; +inf can never become
the food source (strict improvement over +inf is impossible), so if every
evaluation so far failed the food source stays at its initial value (the box
centre) with best fitness +inf.  -inf is kept as is (a finite-looking "best").
"""

from __future__ import annotations

import dataclasses
import importlib
from typing import Any, Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.experimental import io_callback
from jax.flatten_util import ravel_pytree

from . import host_ffi
from .registry import ALSSA_DEFAULTS, OPTIMIZER_NAMES

__all__ = [
    "SwarmState",
    "History",
    "Strategy",
    "ALSSAParams",
    "SwarmParams",
    "SSAParams",
    "RandomSearchParams",
    "median_inf",
    "flat_bounds",
    "inertia_weight",
    "ssa_c1",
    "leader_count",
    "follow_chain",
    "alssa_leader_move",
    "ssa_leader_move",
    "corrected_leader_move",
    "alssa_update",
    "ssa_update",
    "alssa_corrected_update",
    "ALSSA",
    "SSA",
    "RANDOM_SEARCH",
    "ALSSA_CORRECTED",
    "STRATEGIES",
    "get_strategy",
    "minimize",
    "make_minimize",
]


# --------------------------------------------------------------------------
# Hyperparameters (population and num_iterations are static: they fix shapes
# and the scan length; the float coefficients are traced leaves).
# --------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class ALSSAParams:
    """ALSSA hyperparameters (paper defaults, from ``registry.ALSSA_DEFAULTS``).
    ``population`` (N) and ``num_iterations`` (T) are static pytree metadata; the rest are leaves."""

    population: int = 30
    num_iterations: int = 500
    w_max: float = ALSSA_DEFAULTS["w_max"]
    w_min: float = ALSSA_DEFAULTS["w_min"]
    b0: float = ALSSA_DEFAULTS["b0"]
    k0: float = ALSSA_DEFAULTS["k0"]


@dataclasses.dataclass(frozen=True)
class SwarmParams:
    """Hyperparameters of a strategy with no tunable coefficients (SSA, random search, the
    evosax adapters): N samples per iteration and T iterations, both static."""

    population: int = 30
    num_iterations: int = 500


SSAParams = SwarmParams            # the same class under the names earlier releases exported
RandomSearchParams = SwarmParams


jax.tree_util.register_dataclass(
    ALSSAParams,
    data_fields=["w_max", "w_min", "b0", "k0"],
    meta_fields=["population", "num_iterations"],
)
jax.tree_util.register_dataclass(
    SwarmParams, data_fields=[], meta_fields=["population", "num_iterations"]
)


# --------------------------------------------------------------------------
# State, history, strategy containers
# --------------------------------------------------------------------------


class SwarmState(NamedTuple):
    """Optimiser state (a pytree).

    positions:     (N, D) current swarm (the last candidates told).
    fitness:       (N,)   their fitness (NaN mapped to +inf; +inf before evaluation).
    best_position: (D,)   food source F = best position ever seen.
    best_fitness:  ()     its fitness (+inf until a finite evaluation arrives).
    iteration:     ()     int32, number of completed ``tell`` calls.
    key:           PRNG key.
    lower, upper:  (D,)   box bounds.
    inner:         the wrapped library's own state (evosax adapters), () for the native ones.
    """

    positions: jax.Array
    fitness: jax.Array
    best_position: jax.Array
    best_fitness: jax.Array
    iteration: jax.Array
    key: jax.Array
    lower: jax.Array
    upper: jax.Array
    inner: Any = ()


class History(NamedTuple):
    """Per-iteration trace returned by :func:`minimize` (T = num_iterations).

    best_fitness:   (T,)   best-so-far fitness after each iteration.
    best_position:  (T, D) food source after each iteration.
    median_fitness: (T,)   median fitness of that iteration's swarm (inf counts as inf).
    num_failed:     (T,)   int32, candidates of that iteration that scored +inf or NaN.
    Rows from ``final_state.iteration`` on are NaN (-1 for num_failed) when a ``stop`` ended
    the loop early.
    """

    best_fitness: jax.Array
    best_position: jax.Array
    median_fitness: jax.Array
    num_failed: jax.Array


class Strategy(NamedTuple):
    """An optimiser: ``init(key, lower, upper, params) -> state``,
    ``ask(state, params) -> (candidates (N, D), state)``,
    ``tell(state, candidates, fitness, params) -> state``."""

    name: str
    init: Callable[..., SwarmState]
    ask: Callable[..., tuple]
    tell: Callable[..., SwarmState]
    default_params: Any


# --------------------------------------------------------------------------
# Bounds helpers
# --------------------------------------------------------------------------


def _float_dtype():
    return jnp.result_type(float)  # float32, or float64 under jax_enable_x64


def flat_bounds(lower, upper):
    """Ravel pytree bounds. Returns ``(lower (D,), upper (D,), unravel)`` where
    ``unravel((D,)) -> pytree`` shaped like ``lower``. A (D,) array is returned as is."""
    dt = _float_dtype()
    lower = jax.tree.map(lambda x: jnp.asarray(x, dt), lower)
    upper = jax.tree.map(lambda x: jnp.asarray(x, dt), upper)
    lo, unravel = ravel_pytree(lower)
    hi, _ = ravel_pytree(upper)
    if lo.shape != hi.shape:
        raise ValueError(f"lower/upper structures differ: {lo.shape} vs {hi.shape}")
    if not isinstance(lo, jax.core.Tracer) and not isinstance(hi, jax.core.Tracer):
        lo_np, hi_np = np.asarray(lo), np.asarray(hi)      # concrete: checked on the host
        if not (np.all(np.isfinite(lo_np)) and np.all(np.isfinite(hi_np)) and np.all(lo_np < hi_np)):
            raise ValueError(f"lower/upper: need finite bounds with lower < upper element-wise, "
                             f"got {lo_np.tolist()} and {hi_np.tolist()}")
    return lo, hi, unravel


def _check_strategy_and_key(strategy, key, where: str) -> None:
    """TypeError for a strategy that is not a Strategy, or a key that is not a PRNG key."""
    if not isinstance(strategy, Strategy):
        raise TypeError(f"{where}: strategy must be a Strategy (e.g. alssa_jax.ALSSA or "
                        f"alssa_jax.get_strategy(name)), got {type(strategy).__name__}")
    if key is not None and not hasattr(key, "shape"):
        raise TypeError(f"{where}: key must be a PRNG key such as jax.random.PRNGKey(seed), "
                        f"got {type(key).__name__}")


# --------------------------------------------------------------------------
# Pure building blocks (equations)
# --------------------------------------------------------------------------


def inertia_weight(t, T, w_max, w_min):
    """Eq. 30: w = w_max - (w_max - w_min) (t/T)^2 (scalar)."""
    return w_max - (w_max - w_min) * (t / T) ** 2


def ssa_c1(t, T):
    """Eq. 28: c1 = 2 exp(-(4t/T)^2) (scalar)."""
    return 2.0 * jnp.exp(-((4.0 * t / T) ** 2))


def leader_count(t, T, N, rand, b0=0.75, k0=0.2):
    """Eq. 33: r = b0 (tan(-pi t/(4T) + pi/4) - k0 rand); number of leaders
    L = clip(round(r N), 1, N) (round half to even), int32 scalar.
    ``rand`` is ONE uniform(0, 1) draw per iteration."""
    t = jnp.asarray(t, _float_dtype())
    r = b0 * (jnp.tan(-jnp.pi * t / (4.0 * T) + jnp.pi / 4.0) - k0 * rand)
    return jnp.clip(jnp.round(r * N), 1, N).astype(jnp.int32)


def follow_chain(positions, num_leaders):
    """Eq. 29 along the chain: rows ``i < num_leaders`` are kept; each follower
    ``i >= num_leaders`` becomes ``(X_i + X_{i-1}) / 2`` where ``X_{i-1}`` is the
    ALREADY-MOVED salp i-1 (sequential).  positions (N, D), num_leaders int >= 1
    (may be traced) -> (N, D)."""
    n = positions.shape[0]

    def step(prev, inp):
        x, i = inp
        y = jnp.where(i < num_leaders, x, (x + prev) / 2)
        return y, y

    _, out = lax.scan(step, positions[0], (positions, jnp.arange(n)))
    return out


def alssa_leader_move(positions, food, w, rand):
    """Eq. 32 (as printed): X + (w F - X) rand. positions (N, D), food (D,),
    w scalar, rand (N, D) uniform -> (N, D) (applied to every row; mask outside)."""
    return positions + (w * food - positions) * rand


def ssa_leader_move(food, lower, upper, c1, c2, c3):
    """Eq. 27: F + c1((ub-lb) c2 + lb) if c3 >= 0.5 else F - c1((ub-lb) c2 + lb).
    food/lower/upper (D,), c1 scalar, c2, c3 (N, D) uniform -> (N, D)."""
    step = c1 * ((upper - lower) * c2 + lower)
    return jnp.where(c3 >= 0.5, food + step, food - step)


def corrected_leader_move(positions, food, lower, upper, w, c1, rand, c2):
    """Our corrected leader move (NOT in the paper):
    X + (F - X) rand + w c1 (ub - lb)(c2 - 1/2).
    Leaders are pulled toward F itself (not w F) and explore around it with a
    step that decays with c1 (eq. 28) and w (eq. 30); the (ub-lb)(c2-1/2) term is
    SSA's (ub-lb) c2 + lb with random sign made translation invariant (identical
    in distribution for a symmetric box).  rand, c2 (N, D) uniform -> (N, D)."""
    return positions + (food - positions) * rand + w * c1 * (upper - lower) * (c2 - 0.5)


def _leader_mask(n, num_leaders):
    return (jnp.arange(n) < num_leaders)[:, None]


def alssa_update(positions, food, lower, upper, t, params, rand_r, rand_x):
    """One ALSSA move (eq. 30, 33, 32, 29, clip) with explicit random draws.
    positions (N, D), food/lower/upper (D,), t iteration (>= 1), rand_r scalar
    (eq. 33), rand_x (N, D) (eq. 32) -> (candidates (N, D), num_leaders)."""
    n = positions.shape[0]
    T = params.num_iterations
    w = inertia_weight(t, T, params.w_max, params.w_min)
    L = leader_count(t, T, n, rand_r, params.b0, params.k0)
    moved = jnp.where(_leader_mask(n, L), alssa_leader_move(positions, food, w, rand_x), positions)
    return jnp.clip(follow_chain(moved, L), lower, upper), L


def ssa_update(positions, food, lower, upper, t, params, c2, c3):
    """One SSA move (eq. 28, 27 for the first max(N//2, 1) salps, 29, clip) with
    explicit draws c2, c3 (N, D) -> candidates (N, D)."""
    n = positions.shape[0]
    L = max(n // 2, 1)
    c1 = ssa_c1(t, params.num_iterations)
    moved = jnp.where(
        _leader_mask(n, L), ssa_leader_move(food, lower, upper, c1, c2, c3), positions
    )
    return jnp.clip(follow_chain(moved, L), lower, upper)


def alssa_corrected_update(positions, food, lower, upper, t, params, rand_r, rand_x, c2):
    """One corrected-ALSSA move: eq. 33 leader count, :func:`corrected_leader_move`
    for leaders, eq. 29 followers, clip -> (candidates (N, D), num_leaders)."""
    n = positions.shape[0]
    T = params.num_iterations
    w = inertia_weight(t, T, params.w_max, params.w_min)
    c1 = ssa_c1(t, T)
    L = leader_count(t, T, n, rand_r, params.b0, params.k0)
    moved = jnp.where(
        _leader_mask(n, L),
        corrected_leader_move(positions, food, lower, upper, w, c1, rand_x, c2),
        positions,
    )
    return jnp.clip(follow_chain(moved, L), lower, upper), L


# --------------------------------------------------------------------------
# init / tell (shared) and ask (per algorithm)
# --------------------------------------------------------------------------


def _init(key, lower, upper, params):
    """Eq. 26: X = rand(N, D)(ub - lb) + lb; fitness, best fitness = +inf; food
    source = box centre (placeholder until a finite evaluation); iteration 0."""
    lower = jnp.asarray(lower, _float_dtype())
    upper = jnp.asarray(upper, _float_dtype())
    if lower.ndim != 1 or lower.shape != upper.shape:
        raise ValueError(f"bounds must be (D,) vectors, got {lower.shape}, {upper.shape}")
    n = int(params.population)
    if n < 1:
        raise ValueError("population must be >= 1")
    key, sub = jax.random.split(key)
    u = jax.random.uniform(sub, (n, lower.shape[0]), dtype=lower.dtype)
    positions = u * (upper - lower) + lower
    return SwarmState(
        positions=positions,
        fitness=jnp.full((n,), jnp.inf, lower.dtype),
        best_position=(lower + upper) / 2,
        best_fitness=jnp.asarray(jnp.inf, lower.dtype),
        iteration=jnp.asarray(0, jnp.int32),
        key=key,
        lower=lower,
        upper=upper,
    )


def _tell(state, candidates, fitness, params=None):
    """Store candidates/fitness (NaN -> +inf), keep the food source as the best
    ever seen (strict improvement, so +inf never wins), increment iteration."""
    dt = state.best_fitness.dtype
    fitness = jnp.asarray(fitness, dt)
    fitness = jnp.where(jnp.isnan(fitness), jnp.inf, fitness)
    candidates = jnp.asarray(candidates, state.positions.dtype)
    i = jnp.argmin(fitness)
    better = fitness[i] < state.best_fitness
    return state._replace(
        positions=candidates,
        fitness=fitness,
        best_position=jnp.where(better, candidates[i], state.best_position),
        best_fitness=jnp.where(better, fitness[i], state.best_fitness),
        iteration=state.iteration + 1,
    )


def _first_or(state, moved):
    """Iteration 0 returns the initial positions (they must be evaluated first)."""
    return jnp.where(state.iteration == 0, state.positions, moved)


def _alssa_ask(state, params):
    key, k_r, k_x = jax.random.split(state.key, 3)
    dt = state.positions.dtype
    rand_r = jax.random.uniform(k_r, (), dtype=dt)
    rand_x = jax.random.uniform(k_x, state.positions.shape, dtype=dt)
    moved, _ = alssa_update(
        state.positions, state.best_position, state.lower, state.upper,
        state.iteration, params, rand_r, rand_x,
    )
    return _first_or(state, moved), state._replace(key=key)


def _ssa_ask(state, params):
    key, k2, k3 = jax.random.split(state.key, 3)
    dt = state.positions.dtype
    c2 = jax.random.uniform(k2, state.positions.shape, dtype=dt)
    c3 = jax.random.uniform(k3, state.positions.shape, dtype=dt)
    moved = ssa_update(
        state.positions, state.best_position, state.lower, state.upper,
        state.iteration, params, c2, c3,
    )
    return _first_or(state, moved), state._replace(key=key)


def _random_search_ask(state, params):
    key, sub = jax.random.split(state.key)
    u = jax.random.uniform(sub, state.positions.shape, dtype=state.positions.dtype)
    moved = u * (state.upper - state.lower) + state.lower
    return _first_or(state, moved), state._replace(key=key)


def _alssa_corrected_ask(state, params):
    key, k_r, k_x, k2 = jax.random.split(state.key, 4)
    dt = state.positions.dtype
    rand_r = jax.random.uniform(k_r, (), dtype=dt)
    rand_x = jax.random.uniform(k_x, state.positions.shape, dtype=dt)
    c2 = jax.random.uniform(k2, state.positions.shape, dtype=dt)
    moved, _ = alssa_corrected_update(
        state.positions, state.best_position, state.lower, state.upper,
        state.iteration, params, rand_r, rand_x, c2,
    )
    return _first_or(state, moved), state._replace(key=key)


ALSSA = Strategy("alssa", _init, _alssa_ask, _tell, ALSSAParams())
"""Paper ALSSA, eq. 30-33 taken literally: leaders (first L(t) salps, eq. 33)
move X <- X + (w F - X) rand (eq. 32, pulled toward w F, i.e. toward the origin;
no random step around F); followers by eq. 29; clip."""

SSA = Strategy("ssa", _init, _ssa_ask, _tell, SwarmParams())
"""Mirjalili 2017 SSA: first max(N//2, 1) salps lead by eq. 27/28, the rest follow eq. 29."""

RANDOM_SEARCH = Strategy("random_search", _init, _random_search_ask, _tell, SwarmParams())
"""Baseline: N uniform samples in the box per iteration; best ever kept."""

ALSSA_CORRECTED = Strategy("alssa_corrected", _init, _alssa_corrected_ask, _tell, ALSSAParams())
"""Our variant (not the paper's): eq. 33 leader count, leaders
X <- X + (F - X) rand + w c1 (ub - lb)(c2 - 1/2) (see corrected_leader_move),
eq. 29 followers, clip."""

STRATEGIES = {
    "alssa": ALSSA,
    "ssa": SSA,
    "random_search": RANDOM_SEARCH,
    "alssa_corrected": ALSSA_CORRECTED,
}
"""The native strategies (no dependency beyond JAX)."""

EXTERNAL_STRATEGIES = {name: "alssa_jax.evosax_strategies"
                       for name in ("cma_es", "pso", "de", "de_separable")}
"""Strategies from optional libraries: name -> the module whose STRATEGIES holds it."""


def get_strategy(name: str) -> Strategy:
    """Look up a strategy by name (every name of ``registry.OPTIMIZER_NAMES``); ValueError lists
    the allowed names, or says which optional extra a library strategy needs."""
    if name in STRATEGIES:
        return STRATEGIES[name]
    if name in EXTERNAL_STRATEGIES:
        try:
            module = importlib.import_module(EXTERNAL_STRATEGIES[name])
        except ImportError as exc:
            raise ValueError(f"optimizer {name!r} needs evosax: pip install -e '.[evosax]' "
                             f"({exc})") from None
        return module.STRATEGIES[name]
    raise ValueError(
        f"unknown strategy {name!r}; allowed: {', '.join(OPTIMIZER_NAMES)}"
    )


# --------------------------------------------------------------------------
# Driver
# --------------------------------------------------------------------------


def median_inf(x):
    """Median of a 1-D array; +inf counts as +inf (no inf - inf NaN)."""
    s = jnp.sort(x)
    n = s.shape[0]
    if n % 2:
        return s[n // 2]
    return (s[n // 2 - 1] + s[n // 2]) / 2


def _stop_reader(stop) -> Callable:
    """t -> the host flag ``stop.is_set()`` after iteration t (an unbatched bool scalar): an XLA
    FFI call in a CPU or CUDA program (which JAX's persistent cache can then store; see
    :mod:`alssa_jax.host_ffi`), else ``io_callback``."""
    call = host_ffi.flag_fn(stop.is_set)
    if call is not None:
        return call
    return lambda t: io_callback(lambda _t: np.bool_(stop.is_set()),
                                 jax.ShapeDtypeStruct((), jnp.bool_), t, ordered=False)


def _reporter(progress) -> Callable:
    """report(t, best) calling the host's ``progress(int(t), float(best))`` for each element of
    best: an XLA FFI call in a CPU or CUDA program, else ``jax.debug.callback``."""
    call = host_ffi.report_fn(progress)
    if call is not None:
        return call

    def report(t, best):
        progress(int(t), float(best))

    return lambda t, best: jax.debug.callback(report, t, best)


def minimize(
    objective: Callable,
    strategy: Strategy,
    key,
    lower,
    upper,
    *,
    params=None,
    progress: Optional[Callable[[int, float], None]] = None,
    progress_every: int = 1,
    stop=None,
):
    """Run ``params.num_iterations`` (T) iterations of ask -> evaluate -> tell as
    ONE ``lax.while_loop``.

    objective: JAX function of a batch of N candidates -> (N,) fitness.  The
        batch is ``vmap(unravel)(X)``: a pytree like ``lower`` with a leading N
        axis on every leaf; for (D,) array bounds this is simply X (N, D).
    lower, upper: (D,) arrays or matching pytrees (see :func:`flat_bounds`).
    params: strategy hyperparameters (default ``strategy.default_params``).
    progress: optional host function ``progress(iteration, best)`` called from
        inside the compiled loop (an XLA FFI call on the CPU or a CUDA GPU, else ``jax.debug.callback``:
        see :mod:`alssa_jax.host_ffi`) after every
        ``progress_every``-th iteration and after the last one.  Under ``vmap`` it
        is called once per batch member, in order.
    stop: optional host object with ``is_set()`` (a ``threading.Event``), read after every
        iteration (likewise, else ``io_callback``); once set, the loop ends after that iteration and
        ``final_state.iteration`` < T counts the iterations done.  Under ``vmap`` the flag is
        one scalar for the whole batch, so every member stops at the same iteration.  Results
        of a run that is not stopped do not depend on ``stop``.

    Returns ``(final_state, History)``; ``final_state.best_position`` is flat
    (D,): recover the pytree with ``flat_bounds(lower, upper)[2]``.
    Jit with ``jax.jit(minimize, static_argnames=("objective", "strategy",
    "progress", "progress_every", "stop"))`` or use :func:`make_minimize`.
    """
    _check_strategy_and_key(strategy, key, "minimize")
    if params is None:
        params = strategy.default_params
    lo, hi, unravel = flat_bounds(lower, upper)
    T = int(params.num_iterations)
    if T < 1:
        raise ValueError("num_iterations must be >= 1")
    every = int(progress_every)
    if every < 1:
        raise ValueError(f"progress_every must be >= 1, got {progress_every}")
    batch_unravel = jax.vmap(unravel)
    report = None if progress is None else _reporter(progress)
    stop_requested = None if stop is None else _stop_reader(stop)

    def body(carry):
        t, _, state, hist = carry
        candidates, state = strategy.ask(state, params)
        fitness = jnp.reshape(objective(batch_unravel(candidates)), (candidates.shape[0],))
        state = strategy.tell(state, candidates, fitness, params)
        if progress is not None:
            lax.cond((t % every == 0) | (t == T - 1),
                     lambda: report(t, state.best_fitness),
                     lambda: None)
        failed = jnp.sum(~(state.fitness < jnp.inf)).astype(jnp.int32)
        row = History(state.best_fitness, state.best_position, median_inf(state.fitness), failed)
        hist = jax.tree.map(lambda h, r: h.at[t].set(r), hist, row)
        stopped = jnp.asarray(False) if stop is None else stop_requested(t)
        return t + 1, stopped, state, hist

    state0 = strategy.init(key, lo, hi, params)
    dt = state0.best_fitness.dtype
    hist0 = History(jnp.full((T,), jnp.nan, dt), jnp.full((T, lo.shape[0]), jnp.nan, dt),
                    jnp.full((T,), jnp.nan, dt), jnp.full((T,), -1, jnp.int32))
    carry0 = (jnp.asarray(0, jnp.int32), jnp.asarray(False), state0, hist0)
    _, _, state, hist = lax.while_loop(lambda c: (c[0] < T) & ~c[1], body, carry0)
    return state, hist


def make_minimize(
    objective: Callable,
    strategy: Strategy,
    *,
    progress: Optional[Callable[[int, float], None]] = None,
    progress_every: int = 1,
    stop=None,
):
    """Return ``run(key, lower, upper, params=None) -> (final_state, History)``,
    jitted once: new seeds, bounds values or float hyperparameters reuse the
    compiled loop; only a new N, T, D or bounds structure recompiles.
    ``jax.vmap(run)`` over keys is the batched search (:mod:`alssa_jax.search`)."""
    _check_strategy_and_key(strategy, None, "make_minimize")

    def run(key, lower, upper, params=None):
        return minimize(
            objective, strategy, key, lower, upper,
            params=params, progress=progress, progress_every=progress_every, stop=stop,
        )

    return jax.jit(run)
