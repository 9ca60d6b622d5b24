"""The physics: the IRB120 MJCF in MuJoCo / MJX, one forward pass per step (SPEC 1-2).

Kept apart from the task (controller, reference, cost; see `rollout.py`). The plant is eq. 1:
M q'' + C q' + G + F(q') + tau_d = tau, with friction and disturbance entering as generalised
forces computed here in JAX (qfrc_applied = tau - F - tau_d), not as MJCF damping.
"""

from __future__ import annotations

import contextlib
import io
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

with contextlib.redirect_stdout(io.StringIO()):  # MJX prints "Failed to import warp" without it
    from mujoco import mjx
    from mujoco.mjx._src import smooth

from .config import Config, PlantConfig, SimConfig


def build_mj_model(plant: PlantConfig, sim: SimConfig) -> mujoco.MjModel:
    """The MuJoCo C model with the config's armature, timestep and simulation flags."""
    model = mujoco.MjModel.from_xml_path(plant.model)
    if model.nv != 6 or model.nq != 6:
        raise ValueError(f"plant.model: expected a 6-joint hinge arm, got nq={model.nq}, nv={model.nv}")
    model.dof_armature[:] = np.asarray(plant.armature)
    model.dof_damping[:] = 0.0        # friction is F(qdot) of eq. 1, applied as a force
    model.dof_frictionloss[:] = 0.0
    model.opt.timestep = sim.dt
    model.opt.integrator = mujoco.mjtIntegrator.mjINT_EULER
    model.opt.jacobian = mujoco.mjtJacobian.mjJAC_DENSE
    # With zero damping, Euler's implicit-damping pass is an exact no-op; skip its refactorisation.
    model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_EULERDAMP
    if sim.disable_constraints:
        model.opt.disableflags |= (mujoco.mjtDisableBit.mjDSBL_CONSTRAINT
                                   | mujoco.mjtDisableBit.mjDSBL_CONTACT)
    return model


@dataclass(frozen=True, eq=False)
class Plant:
    """The arm in both engines, plus the eq. 1 friction/disturbance constants."""
    mj_model: mujoco.MjModel
    mjx_model: mjx.Model
    data0: mjx.Data           # a template; only qpos/qvel are set per step
    viscous_friction: float
    coulomb_friction: float
    disturbance_frequency: float
    dt: float
    integrator: str
    backend: str = "mjx"
    chain: object = None      # chain.ChainModel when backend is "chain" or "pallas"


def make_plant(cfg: Config) -> Plant:
    """Build the plant for cfg (the MJX model in the current JAX precision)."""
    from .chain import ChainModel   # chain builds on this module's Dynamics

    mj_model = build_mj_model(cfg.plant, cfg.sim)
    mjx_model = mjx.put_model(mj_model, impl="jax")
    chain = ChainModel.from_mj_model(mj_model) if cfg.sim.backend != "mjx" else None
    return Plant(mj_model, mjx_model, mjx.make_data(mjx_model), cfg.plant.viscous_friction,
                 cfg.plant.coulomb_friction, cfg.plant.disturbance_frequency, cfg.sim.dt,
                 cfg.sim.integrator, cfg.sim.backend, chain)


class Dynamics(NamedTuple):
    """One forward pass at (q, qdot): M(q) (6, 6) kg m^2, armature included; C qdot + G (6,) N m."""
    mass: jax.Array
    bias: jax.Array


def dynamics(plant: Plant, q: jax.Array, qvel: jax.Array) -> Dynamics:
    """The position and velocity stages of MuJoCo's forward pass, and nothing else.

    Contacts, constraints, tendons, actuators and sensors are absent, so the stages MJX's
    `forward` would also run are no-ops; skipping them keeps the per-step graph small.
    With backend "chain" (or "pallas"), the same M and bias come from `chain.chain_dynamics`.
    """
    if plant.backend != "mjx":
        from .chain import chain_dynamics

        return chain_dynamics(plant.chain, q, qvel)
    m = plant.mjx_model
    d = plant.data0.replace(qpos=q, qvel=qvel)
    d = smooth.kinematics(m, d)
    d = smooth.com_pos(m, d)
    d = smooth.crb(m, d)
    d = smooth.com_vel(m, d)
    d = smooth.rne(m, d)
    return Dynamics(mjx.full_m(m, d), d.qfrc_bias)


def friction(plant: Plant, qvel):
    """F(qdot) = fv qdot + fc sgn(qdot), N m (eq. 1)."""
    return plant.viscous_friction * qvel + plant.coulomb_friction * jnp.sign(qvel)


def disturbance(plant: Plant, t, amplitude):
    """tau_d = A sin(w t), N m, the same on every joint (it broadcasts against (..., 6))."""
    return amplitude * jnp.sin(plant.disturbance_frequency * t)


def acceleration(plant: Plant, dyn: Dynamics, qvel, tau, t, amplitude):
    """q'' = M^-1 (tau - F - tau_d - (C qdot + G))."""
    qfrc_applied = tau - friction(plant, qvel) - disturbance(plant, t, amplitude)
    if plant.backend != "mjx":
        from .chain import solve_spd

        return solve_spd(dyn.mass, qfrc_applied - dyn.bias)
    chol = jax.scipy.linalg.cho_factor(dyn.mass)
    return jax.scipy.linalg.cho_solve(chol, qfrc_applied - dyn.bias)


def advance(plant: Plant, q, qvel, dyn: Dynamics, tau, t, amplitude):
    """One step of length dt under zero-order-hold tau; dyn is the forward pass at (q, qvel).

    "euler" is MuJoCo's semi-implicit Euler (qdot += dt q''; q += dt qdot) and reuses dyn, so a
    step costs one forward pass. "rk4" re-evaluates the dynamics at its three inner stages.
    """
    dt = plant.dt
    qacc = acceleration(plant, dyn, qvel, tau, t, amplitude)
    if plant.integrator == "euler":
        qvel_next = qvel + dt * qacc
        return q + dt * qvel_next, qvel_next

    def f(qi, vi, ti):
        return vi, acceleration(plant, dynamics(plant, qi, vi), vi, tau, ti, amplitude)

    k1 = (qvel, qacc)
    k2 = f(q + 0.5 * dt * k1[0], qvel + 0.5 * dt * k1[1], t + 0.5 * dt)
    k3 = f(q + 0.5 * dt * k2[0], qvel + 0.5 * dt * k2[1], t + 0.5 * dt)
    k4 = f(q + dt * k3[0], qvel + dt * k3[1], t + dt)
    q_next = q + dt / 6.0 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
    qvel_next = qvel + dt / 6.0 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
    return q_next, qvel_next


def dense_mass_c(model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
    """MuJoCo C's dense M(q) for data (after mj_forward or mj_step1)."""
    out = np.zeros((model.nv, model.nv))
    mujoco.mj_fullM(model, data, out)
    return out
