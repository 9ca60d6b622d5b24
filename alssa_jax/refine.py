"""Gradient refinement of tuned gains with optax, on the search's own objective, inside the box.

From the swarm's best gains g0 the refinement optimises z in R^D with

    gains(z) = lower + (upper - lower) * sigmoid(z)        (always strictly inside the box)

(with log_space, the same on log gains: gains(z) = exp(log lower + log(upper / lower) sigmoid(z)))
by Adam, differentiated end to end through the `lax.scan` metrics rollout (always the scan,
whatever the engine's executor: the kernel and native executors are not differentiable).

mode "forward" (the default) pushes one tangent per gain through the rollout (`jax.jacfwd`: D
tangents, vmapped beside one primal) and stores nothing per step; "reverse" runs one backward pass
(`jax.grad`). Both give the same gradient; for D = 4-6 gains forward mode compiles several times
faster on XLA:CPU (the transposed scan of the chain backend's scalar RNEA is what takes long:
benchmarks/results/refine-modes-{chain,mjx}-cpu.json) and needs no checkpointing.

The best J seen (the search's real objective, `search_objective`'s value) is kept, so the result
is never worse than g0. Points where the rollout diverged score +inf and have
no gradient (the divergence freeze; the gradient is zeroed there): a step that lands there is
undone by keeping the best.

The gradient pass may differ from J in two ways, neither of which changes a forward value that
is kept or reported:
- surrogate_eps > 0: the switching sgn terms (eq. 21's robust term, the multi-power and GFTSM
  reaching laws, Coulomb friction; `joints.switching_sign`) are differentiated as tanh(x / eps)
  (a custom_jvp whose primal stays sgn). With 0 the gradient is the exact derivative of the
  discrete-time closed loop between switching instants, which ignores the switching itself.
- with objective.max_torque, penalty > 0: the descent direction comes from cost + penalty *
  smooth_hinge(relative peak-torque excess) (`objective.smooth_fitness_fn`) instead of the
  search's 1e20 * (1 + excess) step, which has no useful gradient across the limit; which
  iterate is kept is still decided by the real J (an infeasible iterate scores >= 1e20).

Memory: forward mode keeps no tape (constant in the horizon); reverse mode through a plain scan
keeps every step's residuals (measured in
benchmarks/results/refine-memory-cpu.json, `benchmarks/refine_memory.py`); checkpoint = "step"
keeps only the carry of each step and "nested" round(sqrt(K)) carries (`closed_loop.scan_steps`).
"""

from __future__ import annotations

import functools
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from .closed_loop import rollout_metrics
from .joints import sign_surrogate
from .registry import CHECKPOINTS, REFINE_MODES
from .objective import (fitness_fn, max_torque_of, scenario_metrics, search_bounds,
                        smooth_fitness_fn)
from .rollout import Engine


class RefineResult(NamedTuple):
    """The refinement of one gain vector (D gains, S steps)."""
    gains_before: np.ndarray      # (D,)
    gains_after: np.ndarray       # (D,) best seen
    objective_before: float
    objective_after: float
    history: np.ndarray           # (S + 1,) J at each Adam iterate (the first is g0's)
    seconds: float                # compile + run
    steps: int
    learning_rate: float
    surrogate_eps: float = 0.0    # 0: the raw gradient
    penalty: float = 0.0          # smooth-hinge weight of the gradient pass (0: none / no limit)
    checkpoint: str = "none"
    log_space: bool = False
    mode: str = "forward"         # "forward" or "reverse" differentiation


def _checkpoint_mode(checkpoint) -> str:
    """True -> "step", False -> "none", else one of registry.CHECKPOINTS."""
    if checkpoint is True or checkpoint is False:
        return "step" if checkpoint else "none"
    if checkpoint not in CHECKPOINTS:
        raise ValueError(f"refine: checkpoint: allowed {', '.join(CHECKPOINTS)}; got {checkpoint!r}")
    return checkpoint


def _check_mode(mode: str, checkpoint: str) -> str:
    """mode, checked against registry.REFINE_MODES and against checkpoint (reverse mode only)."""
    if mode not in REFINE_MODES:
        raise ValueError(f"refine: mode: allowed {', '.join(REFINE_MODES)}; got {mode!r}")
    if checkpoint != "none" and mode != "reverse":
        raise ValueError(f"refine: checkpoint {checkpoint!r} applies to mode 'reverse' only "
                         f"(forward mode stores no steps)")
    return mode


def gradient_and_value(fn, mode: str):
    """fn: x (D,) -> (loss, value) into x -> (d loss / dx (D,), value), by forward mode (D
    tangents, `jax.jacfwd`) or reverse mode (`jax.grad`); extra arguments pass through."""
    return (jax.jacfwd if mode == "forward" else jax.grad)(fn, has_aux=True)


def _to_z(gains, lo, hi, log_space: bool = False):
    """Inverse of the box transform; gains on a face are moved 1e-6 of the side inside."""
    if log_space:
        gains, lo, hi = jnp.log(gains), jnp.log(lo), jnp.log(hi)
    u = jnp.clip((gains - lo) / (hi - lo), 1e-6, 1 - 1e-6)
    return jnp.log(u) - jnp.log1p(-u)


def _from_z(z, lo, hi, log_space: bool = False):
    if log_space:
        return jnp.exp(jnp.log(lo) + (jnp.log(hi) - jnp.log(lo)) * jax.nn.sigmoid(z))
    return lo + (hi - lo) * jax.nn.sigmoid(z)


def differentiable_metrics(engine: Engine, controller: str, checkpoint="none"):
    """The engine's batched metrics rollout as the scan executor (differentiable): (gains (B,),
    scenarios (B,)) -> Metrics (B,), with `checkpoint` for its reverse mode."""
    return jax.vmap(functools.partial(rollout_metrics, engine.plant, engine.controllers[controller],
                                      engine.task, checkpoint=_checkpoint_mode(checkpoint)))


def refine_objective(engine: Engine, controller: str, *, surrogate_eps: float = 0.0,
                     penalty: float = 0.0, checkpoint="none"):
    """gains (D,) -> (gradient-pass loss, J): J is the search's fitness (+inf where diverged,
    >= 1e20 where infeasible); the loss is J, or with a torque limit and penalty > 0 the
    smooth-hinge fitness. Both from one rollout; see the module docstring."""
    evaluate = scenario_metrics(engine, controller, metrics=differentiable_metrics(
        engine, controller, checkpoint))
    fit = fitness_fn(engine.cfg)
    limit = max_torque_of(engine.cfg)
    smooth = smooth_fitness_fn(engine.cfg, penalty) if limit is not None and penalty > 0 else None

    def objective(gains):
        with sign_surrogate(surrogate_eps):       # read while this is traced
            m = evaluate(gains[None, :])
        j = fit(m, limit)[0]
        return (j if smooth is None else smooth(m, limit)[0]), j

    return objective


def scalar_objective(engine: Engine, controller: str, *, checkpoint="none",
                     surrogate_eps: float = 0.0):
    """J of one gain vector: (D,) -> scalar (+inf where diverged), differentiable (with
    surrogate_eps > 0 its tangent is the surrogate's; its value is J's)."""
    objective = refine_objective(engine, controller, surrogate_eps=surrogate_eps,
                                 checkpoint=checkpoint)
    return lambda gains: objective(gains)[1]


def make_refiner(engine: Engine, controller: str, steps: int, learning_rate: float, *,
                 surrogate_eps: float = 0.0, penalty: float = 0.0, checkpoint="none",
                 log_space: bool = False, mode: str = "forward"):
    """A jitted `refine(g0 (D,), lower (D,), upper (D,)) -> (best gains, best J, J history)`.

    One differentiated rollout a step, and the compiled program holds only that one: step i
    evaluates (d loss/d gains, J) at x_i (x_0 = g0 itself, which may lie on a face; then
    x_i = gains(z_i)), maps the gradient to z by the box transform's diagonal Jacobian and
    takes an Adam step; the last of the steps + 1 evaluations only scores x_steps (its gradient
    and step are not used)."""
    grad_and_j = objective_gradient(engine, controller, mode=mode, checkpoint=checkpoint,
                                    surrogate_eps=surrogate_eps, penalty=penalty)  # in gains
    tx = optax.adam(learning_rate)

    def refine(g0, lo, hi):
        to_x = functools.partial(_from_z, lo=lo, hi=hi, log_space=log_space)

        def body(carry, _):
            x, z, state, best_x, best_j = carry
            grad_x, val = grad_and_j(x)
            better = val < best_j                                # strict: ties keep g0
            best_x = jnp.where(better, x, best_x)
            best_j = jnp.where(better, val, best_j)
            _, dx_dz = jax.jvp(to_x, (z,), (jnp.ones_like(z),))  # diagonal Jacobian
            grad = jnp.where(jnp.isfinite(grad_x), grad_x * dx_dz, 0.0)
            updates, state = tx.update(grad, state, z)
            z = optax.apply_updates(z, updates)
            return (to_x(z), z, state, best_x, best_j), val

        z0 = _to_z(g0, lo, hi, log_space)
        carry = (g0, z0, tx.init(z0), g0, jnp.asarray(jnp.inf, g0.dtype))
        (_, _, _, best_x, best_j), history = jax.lax.scan(body, carry, None, length=steps + 1)
        return best_x, best_j, history

    return jax.jit(refine)


def refine_gains(engine: Engine, controller: str, gains, *, steps: int,
                 learning_rate: float = 0.05, lower=None, upper=None, checkpoint=None,
                 surrogate_eps: float | None = None, penalty: float | None = None,
                 log_space: bool | None = None, mode: str | None = None) -> RefineResult:
    """Refine one (D,) gain vector by `steps` Adam steps inside the box (cfg.search's bounds
    unless given); checkpoint, surrogate_eps, penalty, log_space and mode default to cfg.search's
    refine_checkpoint, refine_surrogate_eps, refine_penalty, log_space and refine_mode. See the
    module docstring."""
    s = engine.cfg.search
    checkpoint = _checkpoint_mode(s.refine_checkpoint if checkpoint is None else checkpoint)
    mode = _check_mode(s.refine_mode if mode is None else mode, checkpoint)
    surrogate_eps = float(s.refine_surrogate_eps if surrogate_eps is None else surrogate_eps)
    penalty = float(s.refine_penalty if penalty is None else penalty)
    log_space = bool(s.log_space if log_space is None else log_space)
    if not isinstance(steps, int) or isinstance(steps, bool) or steps < 1:
        raise ValueError(f"refine_gains: steps must be an integer >= 1, got {steps!r}")
    if not learning_rate > 0:
        raise ValueError(f"refine_gains: learning_rate must be > 0, got {learning_rate!r}")
    for what, v in (("surrogate_eps", surrogate_eps), ("penalty", penalty)):
        if not 0.0 <= v < np.inf:
            raise ValueError(f"refine_gains: {what} must be finite and >= 0, got {v!r}")
    engine.activate()
    lo, hi = search_bounds(engine, controller, lower, upper)
    if log_space and not bool(jnp.all(lo > 0)):
        raise ValueError(f"refine_gains: log_space needs lower > 0, got {np.asarray(lo).tolist()}")
    g0 = jnp.asarray(gains, engine.dtype)
    if g0.shape != lo.shape:
        raise ValueError(f"refine_gains: gains must have shape {lo.shape}, got {g0.shape}")
    if max_torque_of(engine.cfg) is None:
        penalty = 0.0                                     # no limit: the hinge does not enter
    t0 = time.perf_counter()
    key = ("refine", controller, steps, float(learning_rate), surrogate_eps, penalty, checkpoint,
           log_space, mode)
    if key not in engine.cache:
        engine.cache[key] = make_refiner(engine, controller, steps, learning_rate,
                                         surrogate_eps=surrogate_eps, penalty=penalty,
                                         checkpoint=checkpoint, log_space=log_space, mode=mode)
    gains_after, j_after, hist = jax.block_until_ready(engine.cache[key](g0, lo, hi))
    seconds = time.perf_counter() - t0
    hist = np.asarray(hist)
    return RefineResult(np.asarray(g0), np.asarray(gains_after), float(hist[0]), float(j_after),
                        hist, seconds, steps, float(learning_rate), surrogate_eps, penalty,
                        checkpoint, log_space, mode)


def gradient(engine: Engine, controller: str, gains, *, surrogate_eps: float = 0.0,
             penalty: float = 0.0, mode: str = "forward") -> np.ndarray:
    """The gradient pass's d(loss)/dgains at one (D,) gain vector (forward or reverse mode
    through the rollout): dJ/dgains with surrogate_eps = penalty = 0."""
    engine.activate()
    grad = objective_gradient(engine, controller, mode=mode, surrogate_eps=surrogate_eps,
                              penalty=penalty)
    return np.asarray(jax.jit(grad)(jnp.asarray(gains, engine.dtype))[0])


def objective_gradient(engine: Engine, controller: str, *, mode: str = "forward",
                       checkpoint="none", surrogate_eps: float = 0.0, penalty: float = 0.0):
    """gains (D,) -> (d loss/dgains (D,), J) by `mode` (traceable): `refine_objective`'s loss,
    which is J itself unless a torque limit and penalty > 0 put the smooth hinge in it (with
    surrogate_eps > 0 the gradient is the surrogate's; J is J)."""
    checkpoint = _checkpoint_mode(checkpoint)
    mode = _check_mode(mode, checkpoint)
    return gradient_and_value(refine_objective(engine, controller, surrogate_eps=surrogate_eps,
                                               penalty=penalty, checkpoint=checkpoint), mode)


def compiled_gradient(engine: Engine, controller: str, gains, *, checkpoint="none",
                      mode: str = "forward"):
    """`objective_gradient` compiled for one (D,) gain vector (call it with such a vector);
    returns (dJ/dgains (D,), J)."""
    engine.activate()
    grad = objective_gradient(engine, controller, mode=mode, checkpoint=checkpoint)
    return jax.jit(grad).lower(jnp.asarray(gains, engine.dtype)).compile()


def gradient_memory(engine: Engine, controller: str, gains, *, checkpoint="none",
                    mode: str = "forward", compiled=None) -> dict:
    """XLA's memory figures (bytes) for the compiled gradient of J at one gain vector, by `mode`,
    with `checkpoint` ("none", "step", "nested"; True = "step"; reverse mode only); compiled:
    `compiled_gradient`'s."""
    if compiled is None:
        compiled = compiled_gradient(engine, controller, gains, checkpoint=checkpoint, mode=mode)
    m = compiled.memory_analysis()
    fields = ("temp_size_in_bytes", "argument_size_in_bytes", "output_size_in_bytes")
    return {f: int(getattr(m, f)) for f in fields if m is not None and hasattr(m, f)}


def refine_record(result: RefineResult | None, gain_names) -> dict | None:
    """The refinement as a JSON-ready dict (for result.json), or None when it did not run."""
    if result is None:
        return None
    return {"steps": result.steps, "learning_rate": result.learning_rate,
            "surrogate_eps": result.surrogate_eps, "penalty": result.penalty,
            "mode": result.mode, "checkpoint": result.checkpoint, "log_space": result.log_space,
            "objective_before": result.objective_before, "objective_after": result.objective_after,
            "relative_change": (result.objective_after / result.objective_before - 1.0
                                if np.isfinite(result.objective_before) and result.objective_before else None),
            "seconds": result.seconds,
            "gains_before": dict(zip(gain_names, map(float, result.gains_before))),
            "gains_after": dict(zip(gain_names, map(float, result.gains_after)))}


def refine_markdown(result: RefineResult | None, gain_names) -> str:
    """A short tables.md section on the refinement ("" when it did not run)."""
    if result is None:
        return ""
    g = lambda v: ", ".join(f"{k} = {x:.4g}" for k, x in zip(gain_names, v))
    how = [f"lr {result.learning_rate:g}", f"{result.mode} mode"]
    if result.checkpoint != "none":
        how.append(f"checkpoint {result.checkpoint}")
    if result.surrogate_eps:
        how.append(f"tanh(x/{result.surrogate_eps:g}) surrogate")
    if result.penalty:
        how.append(f"hinge weight {result.penalty:g}")
    return ("\n### Gradient refinement (optax Adam inside the box)\n\n"
            "| | J (rad) | gains |\n|---|---|---|\n"
            f"| swarm's best | {result.objective_before:.6g} | {g(result.gains_before)} |\n"
            f"| after {result.steps} steps ({', '.join(how)}) | "
            f"{result.objective_after:.6g} | {g(result.gains_after)} |\n\n"
            f"{result.seconds:.1f} s (compile + run).\n")


__all__ = ["RefineResult", "compiled_gradient", "differentiable_metrics", "gradient",
           "gradient_and_value", "gradient_memory", "make_refiner", "objective_gradient",
           "refine_gains", "refine_markdown", "refine_record", "refine_objective",
           "scalar_objective"]
