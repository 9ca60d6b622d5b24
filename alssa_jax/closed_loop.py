"""The closed loop, written once: one step of physics + controller, and SPEC 4's metric law.

Every executor runs these same functions: the scan executor below (`lax.scan` over time, joints
as the last array axis), the one-kernel executor (`fused_rollout.py`, the same step on
`joints.PerJoint` vectors, or `joints.Lanes` tiles, inside a `fori_loop`), and the MuJoCo C peer (`reference.py`, the
metric law on numpy). Samples are the states the controller sees, at t_k = k dt, k = 0 .. K-1.
A rollout whose state goes non-finite or past `sim.divergence_threshold` has its joint state
frozen at the initial one from then on and scores +inf (its controller state runs on, unobserved).

Executor "scan" (registry.EXECUTORS): `make_metrics_fn(plant, controller, task, cfg)`.
- `rollout_trajectory`: every sample (t, q, qdot, q_d, qdot_d, tau, e, s), for plots;
- `rollout_metrics`: the metrics from running sums in the carry, no per-step storage, so a batch
  of thousands of 10 s rollouts needs memory for the carry only.
Both vmap over controller gains and over `Scenario`s.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from .controllers import Controller, Observation
from .joints import (broadcast_joints, dtype_of, false_like, joint_all, joint_sum, per_rollout,
                     xp_of)
from .plant import Plant, advance, dynamics, rollout_params
from .registry import CHECKPOINTS
from .types import Metrics, Scenario, Task, Trajectory, reference_scalars


class LoopState(NamedTuple):
    """The closed loop's state: q (..., 6) rad, qvel rad/s, the controller's state, diverged ()."""
    q: Any
    qvel: Any
    ctrl: Any
    diverged: Any


def initial_state(controller: Controller, scenario: Scenario) -> LoopState:
    """The state at t = 0 (its joint state is also what a diverged rollout is frozen at)."""
    q = scenario.initial_position
    return LoopState(q, scenario.initial_velocity, controller.init(q), false_like(q))


def closed_loop_step(plant: Plant, controller: Controller, task: Task, gains, scenario: Scenario,
                     state: LoopState, k):
    """One physics step with the controller in the loop (zero-order hold on the step's start).

    Returns (next state, observation, tau): tau is the controller's command (the plant applies it
    saturated at plant.torque_limit). One forward pass feeds both the controller's nominal
    model and the Euler integration; the scenario's payload is in both.
    """
    xp = xp_of(state.q)
    t = k.astype(dtype_of(state.q)) * task.dt
    q_ref, qvel_ref, qacc_ref = (broadcast_joints(x, state.q) for x in reference_scalars(task, t))
    params = rollout_params(plant, scenario)
    dyn = dynamics(plant, state.q, state.qvel, params.link6)
    obs = Observation(state.q, state.qvel, q_ref, qvel_ref, qacc_ref, dyn.mass, dyn.bias,
                      per_rollout(scenario.model_scale, state.q))
    tau, ctrl = controller.step(gains, state.ctrl, obs, t)
    q, qvel = advance(plant, params, state.q, state.qvel, dyn, tau, t)
    thr = task.divergence_threshold
    ok = (joint_all(xp.abs(tau) < jnp.inf) & joint_all(xp.abs(q) < thr)
          & joint_all(xp.abs(qvel) < thr))
    diverged = state.diverged | ~ok
    # Freeze a diverged rollout's joint state at its initial one, so that NaN/Inf never feed the
    # dynamics of later steps. Its controller state runs on: nothing of a diverged rollout is
    # observed (its metrics are +inf, its trajectory NaN), and leaving the 78 RBF weights
    # unselected saves a step 4 % of the GPU kernel's instructions.
    freeze = lambda fresh, x: jax.tree_util.tree_map(lambda a, b: jnp.where(diverged, a, b), fresh, x)
    nxt = LoopState(freeze(scenario.initial_position, q), freeze(scenario.initial_velocity, qvel),
                    ctrl, diverged)
    return nxt, obs, tau


# -- SPEC 4's metrics as running sums ----------------------------------------------------------

class MetricSums(NamedTuple):
    """Running sums over the samples so far, each (..., 6)."""
    abs_error: Any
    steady_abs_error: Any
    steady_max_error: Any
    torque_variation: Any
    last_tau: Any
    peak_torque: Any


def zero_sums(like) -> MetricSums:
    z = xp_of(like).zeros_like(like)
    return MetricSums(z, z, z, z, z, z)


def accumulate(sums: MetricSums, err, tau, k, steady_start: int) -> MetricSums:
    """Add sample k (error e = q - q_d, torque tau, both (..., 6)) to the sums."""
    xp = xp_of(err, tau)
    err = xp.abs(err)
    steady = k >= steady_start
    steady_e = xp.where(steady, err, 0.0)
    return MetricSums(sums.abs_error + err,
                      sums.steady_abs_error + steady_e,
                      xp.maximum(sums.steady_max_error, steady_e),
                      sums.torque_variation + xp.where(k > 0, xp.abs(tau - sums.last_tau), 0.0),
                      tau,
                      xp.maximum(sums.peak_torque, xp.abs(tau)))


def finish(sums: MetricSums, diverged, num_steps: int, steady_start: int) -> Metrics:
    """The metrics of num_steps samples; +inf everywhere where diverged."""
    xp = xp_of(sums.abs_error)
    inf = xp.asarray(float("inf"), dtype_of(sums.abs_error))
    bad = per_rollout(diverged, sums.abs_error)
    pick = lambda x: xp.where(bad, inf, x)
    window = num_steps - steady_start
    return Metrics(xp.where(diverged, inf, joint_sum(sums.abs_error) / (num_steps * 6)),
                   pick(sums.steady_abs_error / window), pick(sums.steady_max_error),
                   pick(sums.torque_variation), pick(sums.peak_torque), diverged)


def metrics_step(plant: Plant, controller: Controller, task: Task, gains, scenario: Scenario,
                 carry, k):
    """One step of the metrics rollout: carry = (LoopState, MetricSums)."""
    state, sums = carry
    nxt, obs, tau = closed_loop_step(plant, controller, task, gains, scenario, state, k)
    return nxt, accumulate(sums, obs.q - obs.q_ref, tau, k, task.steady_start)


# -- the scan executor ------------------------------------------------------------------------

def rollout_trajectory(plant: Plant, controller: Controller, task: Task, gains,
                       scenario: Scenario) -> Trajectory:
    """Simulate the horizon and keep every sample."""

    def body(state, k):
        nxt, obs, tau = closed_loop_step(plant, controller, task, gains, scenario, state, k)
        bad = state.diverged | nxt.diverged
        nan = lambda x: jnp.where(bad, jnp.nan, x)
        rec = Trajectory(k * task.dt, obs.q, obs.qvel, obs.q_ref, obs.qvel_ref, tau,
                         obs.q - obs.q_ref, controller.surface(gains, obs))
        return nxt, jax.tree_util.tree_map(nan, rec)

    ks = jnp.arange(task.num_steps)
    _, traj = jax.lax.scan(body, initial_state(controller, scenario), ks, unroll=task.unroll)
    return traj




def _batched_like_inputs(carry, gains, scenario):
    """carry, every leaf made to depend on the rollout's inputs (values unchanged: where(False)).

    Under vmap the carry's constant leaves (zero sums, the RBF weights, the divergence flag) are
    then batched from the start, as the step makes them: the scan's batching rule batches the
    step's jaxpr once instead of twice (about 0.4 s of tracing each time for the chain step)."""
    ref = jnp.asarray(scenario.initial_position)[0] + jax.tree_util.tree_leaves(gains)[0]
    return jax.tree_util.tree_map(lambda c: jnp.where(False, ref.astype(jnp.result_type(c)), c),
                                  carry)


def scan_steps(step, carry, num_steps: int, unroll: int = 1, checkpoint: str = "none"):
    """carry after `step(carry, k)` for k = 0 .. num_steps - 1, by `lax.scan`.

    checkpoint (memory of reverse mode through it; the forward values are the same):
    "none" stores every step's residuals (O(K) steps' intermediates); "step" wraps the body in
    `jax.checkpoint`, so only the carry of each step is stored (O(K) carries) and the step is
    recomputed in the backward pass; "nested" scans round(sqrt(K))-step blocks, each block and
    each step checkpointed: O(sqrt(K)) carries stored, the forward pass run about twice more.
    """
    if checkpoint not in CHECKPOINTS:
        raise ValueError(f"checkpoint: allowed {', '.join(CHECKPOINTS)}; got {checkpoint!r}")
    if checkpoint == "none":
        body = lambda c, k: (step(c, k), None)
    else:
        one = jax.checkpoint(step, prevent_cse=False)
        body = lambda c, k: (one(c, k), None)
    ks = jnp.arange(num_steps)
    if checkpoint != "nested" or num_steps < 4:
        return jax.lax.scan(body, carry, ks, unroll=unroll)[0]
    block = max(1, int(round(num_steps ** 0.5)))
    outer = num_steps // block

    @functools.partial(jax.checkpoint, prevent_cse=False)
    def run_block(c, kb):
        return jax.lax.scan(body, c, kb, unroll=unroll)[0]

    carry, _ = jax.lax.scan(lambda c, kb: (run_block(c, kb), None), carry,
                            ks[:outer * block].reshape(outer, block))
    return jax.lax.scan(body, carry, ks[outer * block:], unroll=unroll)[0]


def rollout_metrics(plant: Plant, controller: Controller, task: Task, gains,
                    scenario: Scenario, checkpoint: str = "none") -> Metrics:
    """Simulate the horizon keeping only running sums; return SPEC 4's metrics.

    checkpoint: what reverse mode stores (`scan_steps`); only gradients care."""
    step = functools.partial(metrics_step, plant, controller, task, gains, scenario)
    carry = (initial_state(controller, scenario), zero_sums(scenario.initial_position))
    carry = _batched_like_inputs(carry, gains, scenario)
    state, sums = scan_steps(step, carry, task.num_steps, task.unroll, checkpoint)
    return finish(sums, state.diverged, task.num_steps, task.steady_start)


def make_metrics_fn(plant: Plant, controller: Controller, task: Task, cfg=None, *, mesh=None):
    """Executor "scan": fn(gains (B,), scenarios (B,)) -> Metrics (B,), vmapped, not jitted.

    mesh is unused: a sharded caller constrains the batch and XLA's partitioner splits the vmap.
    """
    return jax.vmap(functools.partial(rollout_metrics, plant, controller, task))
