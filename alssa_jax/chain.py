"""A fusion-friendly dynamics backend for the serial 6-hinge chain (same M(q) and bias as MJX).

MJX's `smooth.kinematics/crb/rne` is a long chain of small kernels (gathers, batched gemms,
a Cholesky custom call), so on a GPU a step is latency-bound. Here the same quantities are written
as straight-line scalar arithmetic: 3-vectors are tuples of 3 scalars, 3x3 matrices tuples of 3
rows of 3, the 6 bodies are a Python loop unrolled at trace time, and every model constant is a
Python float baked into the graph. Under `jax.vmap` each scalar becomes a (B,) array, so the whole
step is elementwise and XLA fuses it into very few kernels (no dot_general, gather or custom call).

Constants are folded at trace time: a product with a constant 0 vanishes, with 1 passes through,
so the sparse joint axes and identity body quaternions of the IRB120 cost nothing.

Dynamics backend "chain" (registry.DYNAMICS): `make_dynamics(mj_model)`. Both of its functions
also take the per-joint layout (`joints.PerJoint`), which the one-kernel executor uses, and the
lane layout (`joints.Lanes`) of its multi-lane variant.

Public API
----------
make_dynamics(mj_model)                -> types.DynamicsBackend "chain"
ChainModel.from_mj_model(m)            the chain's constants, from a compiled MuJoCo model
chain_dynamics(model, q, qvel, link6=None)  -> Dynamics(mass (6, 6), bias (6,)), like plant.dynamics
solve_spd(mass, rhs)                   M x = rhs by an unrolled LDL^T (elementwise only)
chain_acceleration(model, q, qvel, qfrc, link6=None)  M^-1 (qfrc - bias), without assembling M

link6 (a payload on the flange): link 6's (mass, com, inertia) as per-rollout traced scalars
(payload.link_with_point_mass) in place of the folded constants; None keeps the constants.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from ._platform import trace_platform
from .joints import Lanes, PerJoint, fold_add, fold_mul, fold_sub, fold_sum, is_const
from .payload import body_inertial, parallel_axis, quat_to_mat
from .types import Dynamics, DynamicsBackend

NBODY = 6

# Scalar arithmetic with trace-time constant folding (joints.fold_*): a "scalar" is either a
# Python float (a model constant, folded) or a jnp value (traced). Traced values are only ever
# combined with Python floats, so they keep their own precision (float32 stays float32).
_const, _mul, _add, _sub, _sum = is_const, fold_mul, fold_add, fold_sub, fold_sum


def _dot(a, b):
    return _sum(*(_mul(x, y) for x, y in zip(a, b)))


def _vadd(a, b):
    return tuple(_add(x, y) for x, y in zip(a, b))


def _vscale(s, a):
    return tuple(_mul(s, x) for x in a)


def _cross(a, b):
    return (_sub(_mul(a[1], b[2]), _mul(a[2], b[1])),
            _sub(_mul(a[2], b[0]), _mul(a[0], b[2])),
            _sub(_mul(a[0], b[1]), _mul(a[1], b[0])))


def _matvec(R, v):
    return tuple(_dot(row, v) for row in R)


def _matTvec(R, v):
    return tuple(_dot((R[0][k], R[1][k], R[2][k]), v) for k in range(3))


def _matmul(A, B):
    return tuple(tuple(_dot(A[a], (B[0][b], B[1][b], B[2][b])) for b in range(3))
                 for a in range(3))


def _symvec(S, v):
    """S v for a symmetric 3x3 S stored as (xx, yy, zz, xy, xz, yz)."""
    xx, yy, zz, xy, xz, yz = S
    return (_sum(_mul(xx, v[0]), _mul(xy, v[1]), _mul(xz, v[2])),
            _sum(_mul(xy, v[0]), _mul(yy, v[1]), _mul(yz, v[2])),
            _sum(_mul(xz, v[0]), _mul(yz, v[1]), _mul(zz, v[2])))


def _rotate_sym(R, S):
    """R S R^T (S, result symmetric, stored as (xx, yy, zz, xy, xz, yz))."""
    xx, yy, zz, xy, xz, yz = S
    full = ((xx, xy, xz), (xy, yy, yz), (xz, yz, zz))
    W = _matmul(R, full)
    def e(a, b):
        return _dot(W[a], R[b])
    return (e(0, 0), e(1, 1), e(2, 2), e(0, 1), e(0, 2), e(1, 2))


def _rot_axis_angle(axis, c, s):
    """Rotation by angle (cos c, sin s) about a constant unit axis: c I + s [a]x + (1-c) a a^T.

    Written as a a^T + c (I - a a^T) + s [a]x so that the entries of a coordinate axis fold to
    exact constants (1 on the axis, 0 off it).
    """
    ax = tuple(float(x) for x in axis)
    skew = ((0.0, -ax[2], ax[1]), (ax[2], 0.0, -ax[0]), (-ax[1], ax[0], 0.0))
    rows = []
    for a in range(3):
        row = []
        for b in range(3):
            aa = ax[a] * ax[b]
            eye = 1.0 if a == b else 0.0
            row.append(_sum(aa, _mul(eye - aa, c), _mul(skew[a][b], s)))
        rows.append(tuple(row))
    return tuple(rows)


_ZERO3 = (0.0, 0.0, 0.0)


# --------------------------------------------------------------------------------------------
# The model
# --------------------------------------------------------------------------------------------


def _floats(a) -> tuple:
    a = np.asarray(a, np.float64)
    if a.ndim == 0:
        return float(a)
    return tuple(_floats(x) for x in a)


@dataclass(frozen=True)
class ChainModel:
    """Constants of a serial chain of 6 hinge bodies, all Python floats (hashable, static).

    Per body i (0-based; MuJoCo body i + 1), in the parent's frame unless noted:
    pos (3), rot = R(body_quat) (3x3), axis = jnt_axis in the body frame (3), qpos0 (hinge
    reference angle), mass, ipos (CoM in the body frame, 3), inertia (body-frame rotational
    inertia about the CoM, R(iquat) diag(body_inertia) R(iquat)^T, stored (xx, yy, zz, xy, xz,
    yz)), armature. gravity (3) is opt.gravity, or zero if gravity is disabled.

    Registered as a pytree with no leaves, so it can ride through jit/vmap/tree_map and its
    constants always stay compile-time literals.
    """
    pos: tuple
    rot: tuple
    axis: tuple
    qpos0: tuple
    mass: tuple
    ipos: tuple
    inertia: tuple
    armature: tuple
    gravity: tuple

    @classmethod
    def from_mj_model(cls, m: mujoco.MjModel) -> "ChainModel":
        """Read the chain from a compiled model; ValueError if it is not a serial 6-hinge chain."""
        def need(cond, what):
            if not cond:
                raise ValueError(f"ChainModel: expected a serial chain of {NBODY} hinge bodies: {what}")

        need(m.nbody == NBODY + 1, f"nbody={m.nbody} (want {NBODY + 1} incl. world)")
        need(m.njnt == NBODY and m.nq == NBODY and m.nv == NBODY,
             f"njnt={m.njnt}, nq={m.nq}, nv={m.nv}")
        need(np.all(m.jnt_type == mujoco.mjtJoint.mjJNT_HINGE), f"jnt_type={m.jnt_type}")
        for i in range(1, NBODY + 1):
            need(m.body_parentid[i] == i - 1, f"body {i} has parent {m.body_parentid[i]}")
            need(m.body_jntnum[i] == 1, f"body {i} has {m.body_jntnum[i]} joints")
            j = m.body_jntadr[i]
            need(j == i - 1 and m.jnt_bodyid[j] == i, f"body {i} joint index {j}")
            need(m.jnt_qposadr[j] == j and m.jnt_dofadr[j] == j, f"joint {j} qpos/dof address")
            need(np.all(m.jnt_pos[j] == 0.0), f"joint {j} pos={m.jnt_pos[j]} (must be the body origin)")
        need(m.body_mass[0] == 0.0, "world body has mass")
        if hasattr(m, "body_gravcomp"):
            need(np.all(m.body_gravcomp == 0.0), "gravity compensation is not supported")

        sl = slice(1, NBODY + 1)
        mass, ipos, inertia = zip(*(body_inertial(m, i) for i in range(1, NBODY + 1)))
        axis = np.asarray(m.jnt_axis, np.float64)
        axis = axis / np.linalg.norm(axis, axis=1, keepdims=True)
        gravity = np.asarray(m.opt.gravity, np.float64)
        if m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_GRAVITY:
            gravity = np.zeros(3)
        return cls(
            pos=_floats(m.body_pos[sl]),
            rot=_floats([quat_to_mat(qt) for qt in m.body_quat[sl]]),
            axis=_floats(axis),
            qpos0=_floats(m.qpos0),
            mass=tuple(mass),
            ipos=tuple(ipos),
            inertia=tuple(inertia),
            armature=_floats(m.dof_armature),
            gravity=_floats(gravity),
        )


jax.tree_util.register_pytree_node(ChainModel, lambda mdl: ((), mdl), lambda mdl, _: mdl)


# --------------------------------------------------------------------------------------------
# Dynamics on scalars
# --------------------------------------------------------------------------------------------


def _hinge_trig(model: ChainModel, qs):
    """(cos, sin) of each hinge's angle q_i - qpos0_i."""
    angles = [_sub(qs[i], model.qpos0[i]) for i in range(NBODY)]
    return [(jnp.cos(a), jnp.sin(a)) for a in angles]


def _dynamics_scalars(model: ChainModel, qs, vs, link6=None, trig=None):
    """(M as a 6x6 nested tuple, bias as a 6-tuple) from per-joint scalars qs, vs.

    Every quantity of body i is kept in body i's own frame (Featherstone's local coordinates), so
    the body constants (CoM, inertia) enter as folded constants and a joint's rotation is the sparse
    rotation about its axis: M(q) by composite rigid bodies, bias = C qdot + G by recursive
    Newton-Euler with qddot = 0 (about half the arithmetic of the same algorithms in world
    coordinates, which rotate every inertia each step).

    trig: the hinges' (cos, sin) where the caller has them (then qs is unused), else None.
    link6: None (the model's constants) or link 6's (mass, com (3 scalars), inertia (6 scalars))
    as per-rollout values (payload.link_with_point_mass), in the body frame like ChainModel's.
    """
    n = NBODY
    mass, ipos, inertia = list(model.mass), list(model.ipos), list(model.inertia)
    if link6 is not None:
        mass[-1], ipos[-1], inertia[-1] = link6[0], tuple(link6[1]), tuple(link6[2])
    if trig is None:
        trig = _hinge_trig(model, qs)
    # R[i]: body i's orientation in its parent's frame (the body's fixed rotation, then the hinge)
    R = [_matmul(model.rot[i], _rot_axis_angle(model.axis[i], *trig[i])) for i in range(n)]
    up = lambda i, v: _matvec(R[i], v)           # body i's coordinates -> its parent's
    down = lambda i, v: _matTvec(R[i], v)        # parent's coordinates -> body i's
    axis, pos = model.axis, model.pos

    # ---- bias: recursive Newton-Euler, qddot = 0, the base accelerating at -gravity
    w_prev, dw_prev, a_prev = _ZERO3, _ZERO3, tuple(-g for g in model.gravity)
    F, N = [], []
    for i in range(n):
        # body i's origin, carried along the rigid link from the parent's origin (parent coords)
        a_o = _vadd(a_prev, _vadd(_cross(dw_prev, pos[i]), _cross(w_prev, _cross(w_prev, pos[i]))))
        w_p, dw_p, a_i = down(i, w_prev), down(i, dw_prev), down(i, a_o)
        wz = _vscale(vs[i], axis[i])
        w_i = _vadd(w_p, wz)
        dw_i = _vadd(dw_p, _cross(w_p, wz))
        c = ipos[i]
        a_c = _vadd(a_i, _vadd(_cross(dw_i, c), _cross(w_i, _cross(w_i, c))))
        F.append(_vscale(mass[i], a_c))
        N.append(_vadd(_symvec(inertia[i], dw_i), _cross(w_i, _symvec(inertia[i], w_i))))
        w_prev, dw_prev, a_prev = w_i, dw_i, a_i
    bias = [None] * n
    f_child, n_child = None, None                 # the child's force and moment, child coords
    for i in reversed(range(n)):
        f_i, n_i = F[i], _vadd(N[i], _cross(ipos[i], F[i]))
        if f_child is not None:
            f_up, n_up = up(i + 1, f_child), up(i + 1, n_child)
            f_i = _vadd(f_i, f_up)
            n_i = _vadd(n_i, _vadd(n_up, _cross(pos[i + 1], f_up)))
        bias[i] = _dot(axis[i], n_i)
        f_child, n_child = f_i, n_i

    # ---- M(q): composite rigid bodies. A composite is (mass m, first moment h = m com, rotational
    # inertia J about the frame's origin), in the frame of its base body.
    def own(i):
        m, c = mass[i], ipos[i]
        return m, _vscale(m, c), tuple(_add(a, b) for a, b in zip(inertia[i], parallel_axis(m, c)))

    def to_parent(i, comp):
        """Composite in body i's frame -> the same bodies in its parent's frame (origin p_i)."""
        m, h, J = comp
        p = pos[i]
        h_r, J_r = up(i, h), _rotate_sym(R[i], J)
        ph = _dot(p, h_r)
        # J about the parent's origin: + m (|p|^2 I - p p^T) + 2 (p . h) I - (p h^T + h p^T)
        moment = lambda a, b: _sub(_mul(2.0, ph) if a == b else 0.0,
                                   _add(_mul(p[a], h_r[b]), _mul(h_r[a], p[b])))
        idx = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))
        J_p = tuple(_add(J_r[k], _add(mass_term, moment(a, b)))
                    for k, ((a, b), mass_term) in enumerate(zip(idx, parallel_axis(m, p))))
        return m, _vadd(h_r, _vscale(m, p)), J_p

    comp = [None] * n
    for i in reversed(range(n)):
        m, h, J = own(i)
        if i + 1 < n:
            mc, hc, Jc = to_parent(i + 1, comp[i + 1])
            m, h, J = _add(m, mc), _vadd(h, hc), tuple(_add(a, b) for a, b in zip(J, Jc))
        comp[i] = (m, h, J)
    M = [[None] * n for _ in range(n)]
    for j in range(n):
        m, h, J = comp[j]
        H = _symvec(J, axis[j])                   # angular momentum about the origin, unit rate
        L = _cross(axis[j], h)                    # linear momentum
        M[j][j] = _add(_dot(axis[j], H), model.armature[j])
        for i in range(j - 1, -1, -1):            # the same momentum in each ancestor's frame
            L_up = up(i + 1, L)
            H = _vadd(up(i + 1, H), _cross(pos[i + 1], L_up))
            L = L_up
            M[i][j] = M[j][i] = _dot(axis[i], H)
    return M, bias


def _ldlt_factor(A, n):
    """Unit-lower L and 1/D with A = L D L^T (only A[i][j], i >= j, read)."""
    L = [[None] * n for _ in range(n)]
    E = [[None] * n for _ in range(n)]           # E_ij = L_ij D_j
    dinv = [None] * n
    for j in range(n):
        Dj = _sub(A[j][j], _sum(*(_mul(E[j][k], L[j][k]) for k in range(j))))
        dinv[j] = 1.0 / Dj
        for i in range(j + 1, n):
            E[i][j] = _sub(A[i][j], _sum(*(_mul(E[i][k], L[j][k]) for k in range(j))))
            L[i][j] = _mul(E[i][j], dinv[j])
    return L, dinv


def _substitute(L, dinv, b):
    n = len(b)
    y = [None] * n
    for i in range(n):
        y[i] = _sub(b[i], _sum(*(_mul(L[i][k], y[k]) for k in range(i))))
    x = [None] * n
    for i in reversed(range(n)):
        x[i] = _sub(_mul(y[i], dinv[i]), _sum(*(_mul(L[k][i], x[k]) for k in range(i + 1, n))))
    return x


def _solve_scalars(A, b):
    L, dinv = _ldlt_factor(A, len(b))
    return _substitute(L, dinv, b)


# --------------------------------------------------------------------------------------------
# Array entry points
# --------------------------------------------------------------------------------------------


def _as_float(x):
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.result_type(float))
    return x


# How the output scalars are assembled into arrays (the keyword `stack`): "concat" (jnp.stack) or
# "dus" (a chain of dynamic_update_slice), or None to pick by backend at trace time. XLA:CPU fuses
# a concatenate with its operands' whole (shared) dependency cones and re-evaluates them per
# output element, which made a step ~2x slower than MJX; separate in-place update fusions avoid
# that. On GPU a single concatenate fusion is one kernel, which is what the latency-bound case
# wants.
STACK_MODES = ("concat", "dus")
# The mode a call with stack=None uses; None: by the platform traced for (_platform.trace_platform).
# benchmarks/hlo_probe.py sets it to compare the two modes on one platform.
STACK: str | None = None


def _stack_mode(stack=None):
    stack = STACK if stack is None else stack
    if stack is not None:
        if stack not in STACK_MODES:
            raise ValueError(f"stack: allowed {', '.join(STACK_MODES)} or None, got {stack!r}")
        return stack
    return "dus" if trace_platform() == "cpu" else "concat"


def _stack(items, like, stack=None):
    """Stack scalars on a new last axis; folded constants are broadcast to like's shape/dtype."""
    items = [jnp.full(like.shape, x, like.dtype) if _const(x) else x.astype(like.dtype)
             for x in items]
    if _stack_mode(stack) == "concat":
        return jnp.stack(items, axis=-1)
    out = jnp.zeros((*like.shape, len(items)), like.dtype)
    zeros = (0,) * like.ndim
    for k, x in enumerate(items):
        out = jax.lax.dynamic_update_slice(out, x[..., None], (*zeros, k))
    return out


def chain_dynamics(model: ChainModel, q, qvel, link6=None, *, stack=None) -> Dynamics:
    """M(q) (6, 6), armature included, and bias = C(q, qdot) qdot + G(q) (6,), like plant.dynamics.

    q, qvel: (..., 6) (the caller normally vmaps over a batch; leading axes also work, as
    everything is elementwise), or PerJoint (then M is a PerJoint of PerJoint rows, unassembled),
    or Lanes (M as for PerJoint, of (block, 1) columns; bias Lanes).
    link6: None, or link 6's (mass kg, com (3 scalars) m, inertia (6 scalars) kg m^2) of this
    rollout (each () or the leading shape of q; see payload.link_with_point_mass).
    stack: how the outputs are assembled (see STACK_MODES; None: by backend).
    """
    if isinstance(q, PerJoint):
        M, bias = _dynamics_scalars(model, q.items, qvel.items, link6)
        return Dynamics(PerJoint(PerJoint(row) for row in M), PerJoint(bias))
    if isinstance(q, Lanes):       # the scalar chain on (block, 1) columns; bias back on lanes
        # the hinges' cos and sin once a lane (_hinge_trig's arithmetic), then to columns
        angle = q - q.from_joints(model.qpos0) if any(model.qpos0) else q
        trig = list(zip(Lanes(jnp.cos(angle.value)).joints(), Lanes(jnp.sin(angle.value)).joints()))
        M, bias = _dynamics_scalars(model, None, qvel.joints(), link6, trig)
        return Dynamics(PerJoint(PerJoint(row) for row in M), q.from_joints(bias))
    q, qvel = _as_float(q), _as_float(qvel)
    like = (q[..., 0] + qvel[..., 0]) * 0.0
    qs = [q[..., i] for i in range(NBODY)]
    vs = [qvel[..., i] for i in range(NBODY)]
    M, bias = _dynamics_scalars(model, qs, vs, link6)
    mass = _stack([x for row in M for x in row], like, stack)
    mass = mass.reshape(*like.shape, NBODY, NBODY)
    return Dynamics(mass, _stack(bias, like, stack))


def solve_spd(mass, rhs):
    """x with mass x = rhs, mass (..., 6, 6) SPD, rhs (..., 6): unrolled LDL^T, elementwise only.

    Only the lower triangle of mass is read. PerJoint mass and rhs: the PerJoint solution; Lanes
    rhs (mass as chain_dynamics returns it for Lanes): the Lanes solution.
    """
    if isinstance(rhs, PerJoint):
        return PerJoint(_solve_scalars([row.items for row in mass.items], list(rhs.items)))
    if isinstance(rhs, Lanes):     # mass: PerJoint rows of (block, 1) columns
        return rhs.from_joints(_solve_scalars([row.items for row in mass.items], rhs.joints()))
    mass, rhs = _as_float(mass), _as_float(rhs)
    n = rhs.shape[-1]
    A = [[mass[..., i, j] if i >= j else None for j in range(n)] for i in range(n)]
    x = _solve_scalars(A, [rhs[..., i] for i in range(n)])
    return jnp.stack(x, axis=-1)


def chain_acceleration(model: ChainModel, q, qvel, qfrc, link6=None, *, stack=None):
    """qacc = M(q)^-1 (qfrc - bias), straight from the scalars (M is never assembled)."""
    q, qvel, qfrc = _as_float(q), _as_float(qvel), _as_float(qfrc)
    like = (q[..., 0] + qvel[..., 0] + qfrc[..., 0]) * 0.0
    M, bias = _dynamics_scalars(model, [q[..., i] for i in range(NBODY)],
                                [qvel[..., i] for i in range(NBODY)], link6)
    rhs = [_sub(qfrc[..., i], bias[i]) for i in range(NBODY)]
    x = _solve_scalars(M, rhs)
    return _stack(x, like, stack)


def make_dynamics(mj_model: mujoco.MjModel) -> DynamicsBackend:
    """The chain backend of mj_model (ValueError if it is not a serial 6-hinge chain)."""
    model = ChainModel.from_mj_model(mj_model)
    return DynamicsBackend("chain", lambda q, qvel, link6=None: chain_dynamics(model, q, qvel, link6),
                           solve_spd, per_joint=True, model=model,
                           flange=(model.mass[-1], model.ipos[-1], model.inertia[-1]))
