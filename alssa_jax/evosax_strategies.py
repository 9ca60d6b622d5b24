"""Established optimisers from evosax 0.3 (CMA-ES, PSO, DE, a DE preset) as alssa_jax Strategies.

    state = strategy.init(key, lower, upper, params)           # params: optimizer.SwarmParams
    candidates, state = strategy.ask(state, params)            # (N, D), inside the box
    state = strategy.tell(state, candidates, fitness, params)  # fitness (N,)

The state is the same :class:`~alssa_jax.optimizer.SwarmState` as the native swarms'; the
evosax state rides in its ``inner`` field, so :func:`~alssa_jax.optimizer.minimize`, ``vmap``
over seeds and the batched search treat every optimiser alike.

Conventions shared with the native optimisers:

* Iteration 0 evaluates the same uniform initial population (eq. 26 of the paper).  PSO and DE
  are seeded with it and its fitness (evosax's population-based ``init``); CMA-ES starts with
  its mean at the best member of it and step size ``CMA_STD_INIT`` of the box.
* Bounds: evosax works in the unit cube u = (x - lower) / (upper - lower); every candidate it
  asks for is clipped to [0, 1]^D (what ALSSA/SSA do in x) and the clipped candidate is the one
  evaluated and told back (a repair, so PSO/DE populations and the CMA-ES update only ever see
  points inside the box).
* NaN fitness is +inf; +inf never becomes the best (``optimizer._tell``).

Needs the optional extra ``pip install -e '.[evosax]'`` (evosax==0.3.2, which pulls flax).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import lax

from . import optimizer as opt
from .registry import MIN_POPULATION

CMA_STD_INIT = 0.25   # CMA-ES initial step size, as a fraction of each side of the box

_CLASSES = {"cma_es": "CMA_ES", "pso": "PSO", "de": "DifferentialEvolution"}
# Storn & Price (1997) for separable objectives: a low crossover rate changes few coordinates a
# trial, so a coordinate-wise structure is searched nearly one axis at a time.
DE_SEPARABLE = {"crossover_rate": 0.1, "differential_weight": 0.5}


@functools.lru_cache(maxsize=None)
def _algorithm(algorithm: str, population: int, dim: int):
    """The evosax algorithm object for (algorithm, N, D); cached so its jitted methods are reused."""
    import evosax.algorithms as algorithms

    if population < MIN_POPULATION[algorithm]:
        raise ValueError(f"{algorithm}: population must be >= {MIN_POPULATION[algorithm]}, "
                         f"got {population}")
    # concrete arrays even when first called inside a trace: the cached object outlives it (a
    # tracer kept in it would leak into the next trace that reuses the object)
    with jax.ensure_compile_time_eval():
        return getattr(algorithms, _CLASSES[algorithm])(population_size=population,
                                                        solution=jnp.zeros(dim))


def _es_params(algorithm: str, es, settings: dict):
    """evosax's default params with ours: CMA-ES's step size, then the strategy's settings (for
    DE, differential_weight also sets its min and max: a fixed F)."""
    params = es.default_params
    if algorithm == "cma_es":
        params = params.replace(std_init=jnp.asarray(CMA_STD_INIT))
    settings = dict(settings)
    if algorithm == "de" and "differential_weight" in settings:
        weight = settings["differential_weight"]
        settings.update(differential_weight_min=weight, differential_weight_max=weight)
    return params.replace(**settings)


def _to_unit(x, state):
    return (x - state.lower) / (state.upper - state.lower)


def _from_unit(u, state):
    return state.lower + jnp.clip(u, 0.0, 1.0) * (state.upper - state.lower)


def _fresh_inner(algorithm, es, params, key, unit_positions, fitness):
    """evosax's state started from the evaluated initial population (unit cube)."""
    if algorithm == "cma_es":
        best = unit_positions[jnp.argmin(fitness)]
        best = jnp.where(jnp.all(fitness == jnp.inf), 0.5, best)   # all failed: box centre
        return es.init(key, best, params)
    return es.init(key, unit_positions, fitness, params)


def make_strategy(algorithm: str, *, name: str | None = None, **settings) -> opt.Strategy:
    """The Strategy for evosax's ``algorithm`` ("cma_es", "pso" or "de").

    settings: fields of the evosax algorithm's params to override (e.g. crossover_rate=0.1 for
    DE); name: the strategy's name (default: the algorithm's).
    """
    if algorithm not in _CLASSES:
        raise ValueError(f"unknown evosax strategy {algorithm!r}; allowed: {', '.join(_CLASSES)}")
    name = name or algorithm
    if settings:
        probe = _algorithm(algorithm, max(MIN_POPULATION[algorithm], 4), 1)
        fields = probe.default_params.__dataclass_fields__
        unknown = sorted(set(settings) - set(fields))
        if unknown:
            raise ValueError(f"{algorithm}: unknown setting(s) {', '.join(unknown)}; allowed: "
                             f"{', '.join(fields)}")
    es_params = lambda es: _es_params(algorithm, es, settings)

    def init(key, lower, upper, params):
        state = opt._init(key, lower, upper, params)
        n, d = state.positions.shape
        es = _algorithm(algorithm, n, d)
        key, sub = jax.random.split(state.key)
        inner = _fresh_inner(algorithm, es, es_params(es), sub, _to_unit(state.positions, state),
                             state.fitness)
        return state._replace(key=key, inner=inner)

    def ask(state, params):
        n, d = state.positions.shape
        es = _algorithm(algorithm, n, d)
        key, sub = jax.random.split(state.key)
        unit, inner = es.ask(sub, state.inner, es_params(es))
        moved = _from_unit(unit, state).astype(state.positions.dtype)
        first = state.iteration == 0
        inner = jax.tree.map(lambda a, b: jnp.where(first, a, b), state.inner, inner)
        return jnp.where(first, state.positions, moved), state._replace(key=key, inner=inner)

    def tell(state, candidates, fitness, params):
        told = opt._tell(state, candidates, fitness, params)      # NaN -> +inf, best kept
        n, d = told.positions.shape
        es = _algorithm(algorithm, n, d)
        key, sub = jax.random.split(told.key)
        unit = _to_unit(told.positions, told)
        es_fitness = told.fitness.astype(jnp.result_type(float))

        def later(inner):
            new, _ = es.tell(sub, unit, es_fitness, inner, es_params(es))
            return new

        inner = lax.cond(state.iteration == 0,
                         lambda inner: _fresh_inner(algorithm, es, es_params(es), sub, unit,
                                                    es_fitness),
                         later, told.inner)
        return told._replace(key=key, inner=inner)

    return opt.Strategy(name, init, ask, tell, opt.SwarmParams())


CMA_ES = make_strategy("cma_es")
"""CMA-ES (Hansen), evosax ``CMA_ES`` with its default weights and learning rates."""

PSO = make_strategy("pso")
"""Particle swarm (Kennedy & Eberhart), evosax ``PSO`` (w 0.75, c1 1.5, c2 2.0)."""

DE = make_strategy("de")
"""Differential evolution (Storn & Price) rand-to-best/1/bin, evosax defaults (F 0.8, CR 0.9)."""

DE_SEPARABLE_STRATEGY = make_strategy("de", name="de_separable", **DE_SEPARABLE)
"""The same DE with Storn & Price's setting for separable objectives (CR 0.1, F 0.5): strong on
Rastrigin-like problems, weaker than CMA-ES where the coordinates are coupled (Rosenbrock)."""

STRATEGIES = {"cma_es": CMA_ES, "pso": PSO, "de": DE, "de_separable": DE_SEPARABLE_STRATEGY}

__all__ = ["CMA_ES", "CMA_STD_INIT", "DE", "DE_SEPARABLE", "DE_SEPARABLE_STRATEGY", "PSO",
           "STRATEGIES", "make_strategy"]
