"""The reference peer: the same controller law in numpy stepping MuJoCo C.

Per step, for each of B MjData in lock-step: `mj_step1` (position and velocity stages: M and
qfrc_bias at the step's start), the numpy controller on the whole batch, qfrc_applied = tau - F -
tau_d, `mj_step2` (acceleration and Euler integration). This is the validated path the MJX rollout
is tested against, and the C-loop peer the benchmarks time. Euler only.

Only the dynamics and the integration are MuJoCo C's: the controller (`controllers.py`), the
reference trajectory (`types.reference_scalars`), friction and disturbance
(`plant.applied_force`) and the metric sums (`closed_loop.accumulate`) are the same functions the
executors run, here on numpy arrays.
"""

from __future__ import annotations

import mujoco
import numpy as np

from .closed_loop import accumulate, finish, zero_sums
from .config import Config
from .controllers import Observation, default_gains, make_controller
from .plant import PlantParams, applied_force, build_mj_model
from .types import Metrics, Task, Trajectory, reference_scalars


def reference_rollout(cfg: Config, controller: str, params=None, *, batch: int = 1,
                      num_steps: int | None = None, record: bool = True):
    """Roll out `batch` copies (gains (B, D) or one dict/vector broadcast) with MuJoCo C.

    Returns (Trajectory of (K, B, ...) numpy arrays or None, list of B Metrics).
    """
    if cfg.sim.integrator != "euler":
        raise ValueError("the C reference loop implements sim.integrator = 'euler' only")
    model = build_mj_model(cfg.plant, cfg.sim)
    task = Task.from_config(cfg)
    steps = task.num_steps if num_steps is None else num_steps
    ctrl = make_controller(controller, cfg)
    if params is None:
        params = default_gains(controller, cfg)
    if isinstance(params, dict):
        vec = np.array([params[k] for k in ctrl.gain_names], dtype=float)
    else:
        vec = np.asarray(params, dtype=float)
    vec = np.broadcast_to(vec, (batch, len(ctrl.gain_names)))
    gains = ctrl.gains(vec[:, None, :])   # each gain (B, 1), broadcasting over joints
    state = ctrl.init(np.zeros((batch, 6)))

    datas = [mujoco.MjData(model) for _ in range(batch)]
    for d in datas:
        d.qpos[:] = cfg.task.initial_position
        d.qvel[:] = cfg.task.initial_velocity
    scale = cfg.plant.model_scale
    params = PlantParams(cfg.plant.viscous_friction, cfg.plant.coulomb_friction,
                         cfg.plant.disturbance_amplitude, cfg.plant.disturbance_frequency,
                         tuple(cfg.plant.torque_limit))
    mass = np.zeros((batch, 6, 6))
    bias = np.zeros((batch, 6))
    q = np.zeros((batch, 6))
    qvel = np.zeros((batch, 6))
    rec = {k: np.zeros((steps, batch, 6)) for k in ("q", "qvel", "q_ref", "qvel_ref", "tau", "e", "s")} \
        if record else None
    steady = min(task.steady_start, steps - 1)
    sums = zero_sums(np.zeros((batch, 6)))
    finite = np.ones(batch, bool)
    for k in range(steps):
        t = k * task.dt
        for b, d in enumerate(datas):
            mujoco.mj_step1(model, d)
            mujoco.mj_fullM(model, d, mass[b])
            bias[b] = d.qfrc_bias
            q[b] = d.qpos
            qvel[b] = d.qvel
        q_ref, qvel_ref, qacc_ref = (x * np.ones(6) for x in reference_scalars(task, np.float64(t)))
        obs = Observation(q, qvel, q_ref, qvel_ref, qacc_ref, mass, bias, scale)
        tau, state = ctrl.step(gains, state, obs, t)
        applied = applied_force(params, qvel, tau, np.float64(t))
        for b, d in enumerate(datas):
            d.qfrc_applied[:] = applied[b]
            mujoco.mj_step2(model, d)
        sums = accumulate(sums, q - q_ref, tau, k, steady)
        finite &= np.all(np.isfinite(q - q_ref), -1) & np.all(np.isfinite(tau), -1)
        if record:
            for name, val in (("q", q), ("qvel", qvel), ("q_ref", q_ref), ("qvel_ref", qvel_ref),
                              ("tau", tau), ("e", q - q_ref), ("s", ctrl.surface(gains, obs))):
                rec[name][k] = val
    out = finish(sums, ~finite, steps, steady)
    metrics = [Metrics(float(out.objective[b]), *(x[b] for x in out[1:5]), bool(~finite[b]))
               for b in range(batch)]
    traj = Trajectory(np.arange(steps) * task.dt, **rec) if record else None
    return traj, metrics


def metrics_list_to_batch(metrics: list[Metrics]) -> Metrics:
    """Stack a list of per-rollout Metrics into one batched Metrics of numpy arrays."""
    return Metrics(*(np.stack([np.asarray(getattr(m, f)) for m in metrics]) for f in Metrics._fields))
