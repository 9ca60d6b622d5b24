"""The whole metrics rollout as one GPU kernel: `sim.backend = "pallas"`.

On a GPU the `lax.scan` rollout is latency-bound: every 1 ms step is a few kernel launches, and
the paper's search is 5e6 steps one after another. Here one Pallas (Triton) kernel runs the entire
horizon: each GPU thread owns one rollout and keeps its state (q, qdot, the 13 x 6 RBF weights,
the metric sums) in registers for all K steps, so a batch of rollouts is a single launch.

The step is the same arithmetic as `rollout._closed_loop_step` + `rollout_metrics` with the chain
backend (fused RNEA/CRBA scalars from `chain.py`), written per joint: every quantity is one
(block,) vector, because Triton tensors must have power-of-two shapes and a joint axis of 6 has
none. The elementwise laws come from `controllers.py`; only the 6x6 products and the RBF sums are
spelled out here. Results match the scan rollout to rounding (asserted in tests/test_fused.py).

Off a GPU the kernel runs in Pallas' interpreter (for tests; use "chain" for speed on a CPU).

Public API
----------
make_metrics_fn(plant, controller, task, cfg)   (gains (B,), scenarios (B,)) -> Metrics (B,)
lower_for_gpu(engine, controller, batch)        the kernel rollout lowered for CUDA, on any host
"""

from __future__ import annotations

import warnings
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl

from . import controllers as ctl
from .chain import NBODY, _dynamics_scalars, _mul, _solve_scalars
from .config import Config
from .plant import disturbance, friction
from .rollout import Metrics, reference_scalars
from .sharding import current_mesh

BLOCK = 32          # rollouts per kernel instance: one warp, one rollout per thread
IN_ROWS = 32        # packed inputs: gains (<= 6), q0 (6), qdot0 (6), disturbance, model scale
OUT_ROWS = 32       # packed outputs: J, steady mean (6), steady max (6), variation (6), peak (6), diverged
N = NBODY


class _Obs(NamedTuple):
    """controllers.Observation, per joint: lists of 6 (block,) vectors; mass a 6x6 nested list."""
    q: list
    qvel: list
    q_ref: list
    qvel_ref: list
    qacc_ref: list
    mass: list
    bias: list


def _matvec(mat, vec):
    return [sum((_mul(mat[i][j], vec[j]) for j in range(N)), 0.0) for i in range(N)]


class _Law(NamedTuple):
    init: Callable[[Any], Any]                 # zero (block,) -> controller state pytree
    step: Callable[..., Any]                   # (gains, state, obs) -> (tau list, state)


def _tsm_law(cfg: Config, reaching: Callable) -> _Law:
    """ALSSA-RBFTSM / RBF-FNTSM, eq. 6-22, exactly as controllers._tsm_controller."""
    tsm, dt = cfg.tsm, cfg.sim.dt
    centres = tuple(float(c) for c in tsm.rbf_centres)
    width2 = 2.0 * tsm.rbf_width ** 2
    rate = tsm.adaptation_sign * tsm.gamma * dt

    def init(zero):
        return [[zero] * N for _ in centres]                       # W_hat[c][joint] = 0

    def step(g: ctl.TSMGains, weights, obs: _Obs):
        e = [obs.q[i] - obs.q_ref[i] for i in range(N)]
        edot = [obs.qvel[i] - obs.qvel_ref[i] for i in range(N)]
        pw = [ctl._powers(jnp.abs(e[i]), tsm.lam, tsm.lam - 1.0) for i in range(N)]
        s = [ctl._surface(g.alpha, g.beta, e[i], edot[i], pw[i][0]) for i in range(N)]
        inner = [obs.qacc_ref[j] - (g.alpha * edot[j] + g.beta * tsm.lam * pw[j][1] * edot[j])
                 for j in range(N)]
        u_eq = [a + b for a, b in zip(_matvec(obs.mass, inner), obs.bias)]          # eq. 8
        u_sw = _matvec(obs.mass, [reaching(g, s[j], tsm.a1, tsm.a2) for j in range(N)])
        x = e + edot
        h = [jnp.exp(-sum(((xk - c) ** 2 for xk in x), 0.0) / width2) for c in centres]  # eq. 14
        f_hat = [sum((weights[c][i] * h[c] for c in range(len(centres))), 0.0) for i in range(N)]
        tau = [u_eq[i] - u_sw[i] + f_hat[i] - tsm.eps_n * jnp.sign(s[i]) for i in range(N)]
        new = [[weights[c][i] + rate * (h[c] * s[i]) for i in range(N)] for c in range(len(centres))]
        return tau, new

    return _Law(init, step)


def _gftsm_law(cfg: Config) -> _Law:
    """GFTSM, exactly as controllers._gftsm_controller."""
    gf = cfg.gftsm
    r_surface, r_reach = gf.q0 / gf.p0, gf.q / gf.p

    def step(g: ctl.GFTSMGains, state, obs: _Obs):
        accel = []
        for i in range(N):
            e, edot = obs.q[i] - obs.q_ref[i], obs.qvel[i] - obs.qvel_ref[i]
            s = ctl.sliding_surface(g.alpha, g.beta, r_surface, e, edot)
            (guarded,) = ctl._powers(jnp.maximum(jnp.abs(e), gf.singularity_guard), r_surface - 1.0)
            (reach,) = ctl._powers(jnp.abs(s), r_reach)
            s_dot = -g.phi * s - g.gamma * reach * jnp.sign(s)
            accel.append(obs.qacc_ref[i] - g.alpha * edot - g.beta * r_surface * guarded * edot + s_dot)
        return [a + b for a, b in zip(_matvec(obs.mass, accel), obs.bias)], state

    return _Law(lambda zero: (), step)


_LAWS = {
    "alssa_rbftsm": lambda cfg: _tsm_law(cfg, ctl.novel_reaching),
    "rbf_fntsm": lambda cfg: _tsm_law(cfg, ctl.multipower_reaching),
    "gftsm": _gftsm_law,
}


def _kernel(in_ref, out_ref, *, law: _Law, gains_type, num_gains: int, plant, task, dtype):
    """One block of rollouts, the whole horizon; see rollout.rollout_metrics for the meaning."""
    row = lambda i: in_ref[i, :]
    gains = gains_type(*(row(i) for i in range(num_gains)))
    o = num_gains
    q0 = [row(o + i) for i in range(N)]
    qv0 = [row(o + N + i) for i in range(N)]
    amplitude, scale = row(o + 2 * N), row(o + 2 * N + 1)
    zero = q0[0] * 0.0
    chain, dt = plant.chain, task.dt
    thr = task.divergence_threshold

    def solve(mass, bias, qv, tau, t):              # plant.acceleration, chain backend
        dist = disturbance(plant, t, amplitude)
        return _solve_scalars(mass, [tau[i] - friction(plant, qv[i]) - dist - bias[i] for i in range(N)])

    def accel(q, qv, tau, t):                       # a fresh forward pass (rk4's inner stages)
        return solve(*_dynamics_scalars(chain, q, qv), qv, tau, t)

    def body(k, carry):
        q, qv, ctrl, diverged, sums = carry
        t = k.astype(dtype) * dt
        q_ref, qvel_ref, qacc_ref = reference_scalars(task, t)
        mass, bias = _dynamics_scalars(chain, q, qv)
        obs = _Obs(q, qv, [q_ref] * N, [qvel_ref] * N, [qacc_ref] * N,
                   [[_mul(scale, mass[i][j]) for j in range(N)] for i in range(N)],
                   [scale * b for b in bias])
        tau, ctrl_next = law.step(gains, ctrl, obs)
        qacc = solve(mass, bias, qv, tau, t)
        if plant.integrator == "euler":
            qv_next = [qv[i] + dt * qacc[i] for i in range(N)]
            q_next = [q[i] + dt * qv_next[i] for i in range(N)]
        else:
            q_next, qv_next = _rk4(accel, q, qv, qacc, tau, t, dt)
        ok = None
        for i in range(N):
            ok_i = (jnp.abs(tau[i]) < jnp.inf) & (jnp.abs(q_next[i]) < thr) & (jnp.abs(qv_next[i]) < thr)
            ok = ok_i if ok is None else ok & ok_i
        diverged_next = diverged | ~ok
        fresh = (q0, qv0, law.init(zero))
        q_next, qv_next, ctrl_next = jax.tree_util.tree_map(
            lambda f, x: jnp.where(diverged_next, f, x), fresh, (q_next, qv_next, ctrl_next))

        abs_err, steady_err, steady_max, variation, last_tau, peak = sums
        err = [jnp.abs(q[i] - q_ref) for i in range(N)]
        steady = k >= task.steady_start
        first = k > 0
        steady_e = [jnp.where(steady, x, 0.0) for x in err]
        sums = ([abs_err[i] + err[i] for i in range(N)],
                [steady_err[i] + steady_e[i] for i in range(N)],
                [jnp.maximum(steady_max[i], steady_e[i]) for i in range(N)],
                [variation[i] + jnp.where(first, jnp.abs(tau[i] - last_tau[i]), 0.0) for i in range(N)],
                list(tau),
                [jnp.maximum(peak[i], jnp.abs(tau[i])) for i in range(N)])
        return q_next, qv_next, ctrl_next, diverged_next, sums

    z6 = [zero] * N
    carry = (q0, qv0, law.init(zero), zero < zero, (z6, z6, z6, z6, z6, z6))
    _, _, _, diverged, sums = jax.lax.fori_loop(0, task.num_steps, body, carry)
    abs_err, steady_err, steady_max, variation, _, peak = sums
    inf = jnp.full_like(zero, jnp.inf)
    pick = lambda x: jnp.where(diverged, inf, x)
    window = task.num_steps - task.steady_start
    total = sum(abs_err[1:], abs_err[0])
    outputs = ([pick(total / (task.num_steps * 6))] + [pick(x / window) for x in steady_err]
               + [pick(x) for x in steady_max] + [pick(x) for x in variation]
               + [pick(x) for x in peak] + [jnp.where(diverged, 1.0, 0.0).astype(dtype)])
    for i, x in enumerate(outputs):
        out_ref[i, :] = x
    for i in range(len(outputs), OUT_ROWS):
        out_ref[i, :] = zero


def _rk4(accel, q, qv, qacc, tau, t, dt):
    """plant.advance's "rk4" branch, per joint."""
    def f(qi, vi, ti):
        return vi, accel(qi, vi, tau, ti)

    k1 = (qv, qacc)
    k2 = f([x + 0.5 * dt * y for x, y in zip(q, k1[0])], [x + 0.5 * dt * y for x, y in zip(qv, k1[1])], t + 0.5 * dt)
    k3 = f([x + 0.5 * dt * y for x, y in zip(q, k2[0])], [x + 0.5 * dt * y for x, y in zip(qv, k2[1])], t + 0.5 * dt)
    k4 = f([x + dt * y for x, y in zip(q, k3[0])], [x + dt * y for x, y in zip(qv, k3[1])], t + dt)
    q_next = [q[i] + dt / 6.0 * (k1[0][i] + 2 * k2[0][i] + 2 * k3[0][i] + k4[0][i]) for i in range(N)]
    qv_next = [qv[i] + dt / 6.0 * (k1[1][i] + 2 * k2[1][i] + 2 * k3[1][i] + k4[1][i]) for i in range(N)]
    return q_next, qv_next


def _compiler_params():
    from jax.experimental.pallas import triton as pl_triton

    return pl_triton.CompilerParams(num_warps=1, num_stages=1)


def make_metrics_fn(plant, controller: ctl.Controller, task, cfg: Config, *,
                    interpret: bool | None = None):
    """The batched metrics rollout of `controller` as one kernel launch.

    Returns fn(gains, scenarios) -> rollout.Metrics, with a gains pytree of (B,) leaves and a
    batched Scenario (B,), like `jax.vmap(rollout_metrics)`. interpret: run Pallas' interpreter
    (default: whenever the default backend is not a GPU).
    """
    law = _LAWS[controller.name](cfg)
    num_gains = len(controller.gain_names)
    if interpret is None:
        interpret = jax.default_backend() != "gpu"
    if not interpret:   # JAX 0.11 warns at every Triton lowering; Mosaic GPU needs 128-lane blocks
        warnings.filterwarnings("ignore", message="The Pallas Triton backend is deprecated",
                                category=DeprecationWarning)

    def call(packed):
        kernel = lambda i, o: _kernel(i, o, law=law, gains_type=controller.gains_type,
                                      num_gains=num_gains, plant=plant, task=task,
                                      dtype=packed.dtype)
        width = packed.shape[1]
        return pl.pallas_call(
            kernel, out_shape=jax.ShapeDtypeStruct((OUT_ROWS, width), packed.dtype),
            grid=(width // BLOCK,),
            in_specs=[pl.BlockSpec((IN_ROWS, BLOCK), lambda b: (0, b))],
            out_specs=pl.BlockSpec((OUT_ROWS, BLOCK), lambda b: (0, b)),
            interpret=interpret, compiler_params=None if interpret else _compiler_params(),
            name=f"fused_rollout_{controller.name}")(packed)

    def fn(gains, scenarios) -> Metrics:
        leaves = list(gains)
        batch = leaves[0].shape[0]
        dtype = leaves[0].dtype
        rows = (leaves + [scenarios.initial_position[:, i] for i in range(N)]
                + [scenarios.initial_velocity[:, i] for i in range(N)]
                + [scenarios.disturbance_amplitude, scenarios.model_scale])
        rows = [jnp.broadcast_to(jnp.asarray(r, dtype), (batch,)) for r in rows]
        rows += [jnp.zeros((batch,), dtype)] * (IN_ROWS - len(rows))
        packed = jnp.stack(rows)
        mesh = current_mesh()
        lanes = BLOCK * (1 if mesh is None else mesh.size)
        width = -(-batch // lanes) * lanes
        packed = jnp.pad(packed, ((0, 0), (0, width - batch)), mode="edge")   # pad with real rollouts
        if mesh is None:
            out = call(packed)
        else:
            spec = jax.sharding.PartitionSpec(None, "batch")
            out = jax.shard_map(call, mesh=mesh, in_specs=spec, out_specs=spec,
                                check_vma=False)(packed)
        out = out[:, :batch]
        cols = lambda lo: out[lo:lo + N].T
        return Metrics(out[0], cols(1), cols(1 + N), cols(1 + 2 * N), cols(1 + 3 * N),
                       out[1 + 4 * N] > 0.5)

    return fn


def lower_for_gpu(engine, controller: str, batch: int = BLOCK):
    """The kernel rollout of `controller` (unit gains, default scenario) lowered for CUDA.

    Works on a host without a GPU: what a GPU build would compile (jax.stages.Lowered).
    """
    fn = make_metrics_fn(engine.plant, engine.controllers[controller], engine.task, engine.cfg,
                         interpret=False)
    gains = engine.gains(controller, jnp.ones((batch, len(engine.controllers[controller].gain_names))))
    scenarios = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (batch, *x.shape)),
                                       engine.scenario())
    return jax.jit(fn).trace(gains, scenarios).lower(lowering_platforms=("cuda",))


__all__ = ["make_metrics_fn", "lower_for_gpu", "BLOCK"]
