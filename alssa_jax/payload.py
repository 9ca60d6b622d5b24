"""A payload on the flange as a change of link 6's inertial parameters (parallel-axis theorem).

A point mass m_p (optionally with its own rotational inertia I_p about its centre) rigidly fixed at
p in link 6's frame turns link 6's (m, c, I_c) into
    m' = m + m_p,   c' = c + (m_p / m') (p - c),
    I'_c' = I_c + m S(c - c') + m_p S(p - c') + I_p,   S(r) = |r|^2 1 - r r^T,
exactly what MuJoCo computes for a child body of that mass, so M(q) and C(q, qdot) qdot + G(q) of
the arm with the payload follow from the same dynamics code with link 6's parameters replaced.
Written so that m_p = 0 returns link 6's own values exactly (c' = c + 0, I' = I + 0 + 0).
Inertias are 6-vectors (xx, yy, zz, xy, xz, yz).

Public API
----------
body_inertial(mj_model, body)          (mass, com (3), inertia (6)) of a body, Python floats, body frame
link_with_point_mass(link, m_p, p)     the same on scalars (Python floats or per-rollout arrays)
add_point_mass(mass, com, inertia, m_p, p, I_p=None, xp=np)   the same on arrays
"""

from __future__ import annotations

import mujoco
import numpy as np

from .joints import fold_add, fold_mul, fold_sub


def quat_to_mat(q) -> np.ndarray:
    """The rotation matrix (3, 3) of a quaternion (w, x, y, z), normalised first."""
    w, x, y, z = np.asarray(q, np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def body_inertial(m: mujoco.MjModel, body: int) -> tuple:
    """A body's (mass kg, CoM (3,) m, inertia (6,) kg m^2 about the CoM), in the body's frame.

    Python floats. Honours the compiler's body_sameframe flag as MuJoCo's kinematics does: for
    BODY the inertial frame is the body frame (ipos, iquat ignored), for BODYROT iquat is ignored.
    """
    same = int(np.asarray(getattr(m, "body_sameframe", np.zeros(m.nbody, int)))[body])
    iquat, ipos = m.body_iquat[body], np.array(m.body_ipos[body], np.float64)
    if same in (int(mujoco.mjtSameFrame.mjSAMEFRAME_BODY), int(mujoco.mjtSameFrame.mjSAMEFRAME_BODYROT)):
        iquat = np.array([1.0, 0.0, 0.0, 0.0])
    if same == int(mujoco.mjtSameFrame.mjSAMEFRAME_BODY):
        ipos[:] = 0.0
    R = quat_to_mat(iquat)
    inertia = R @ np.diag(m.body_inertia[body]) @ R.T
    inertia = 0.5 * (inertia + inertia.T)
    six = [inertia[0, 0], inertia[1, 1], inertia[2, 2], inertia[0, 1], inertia[0, 2], inertia[1, 2]]
    return float(m.body_mass[body]), tuple(float(x) for x in ipos), tuple(float(x) for x in six)


def parallel_axis(mass, r):
    """mass (|r|^2 I - r r^T) as (xx, yy, zz, xy, xz, yz): a point mass's inertia about a point r
    away (the parallel-axis term), on scalars (constants folded)."""
    x, y, z = r
    sq = lambda a, b: fold_add(fold_mul(a, a), fold_mul(b, b))
    return (fold_mul(mass, sq(y, z)), fold_mul(mass, sq(x, z)), fold_mul(mass, sq(x, y)),
            fold_mul(-1.0, fold_mul(mass, fold_mul(x, y))),
            fold_mul(-1.0, fold_mul(mass, fold_mul(x, z))),
            fold_mul(-1.0, fold_mul(mass, fold_mul(y, z))))


def link_with_point_mass(link, payload_mass, payload_pos, payload_inertia=None) -> tuple:
    """link = (mass, com (3 scalars), inertia (6 scalars)) with a point mass added, same layout.

    Scalars are Python floats (folded at trace time) or per-rollout arrays of one shape (a ()
    tracer under vmap, a (block,) vector in the one-kernel rollout); payload_pos: 3 scalars in
    the link's frame (m); payload_inertia: 6 scalars about the payload's centre, or None.
    """
    mass, com, inertia = link
    total = fold_add(mass, payload_mass)
    share = payload_mass / total
    com_new = tuple(fold_add(c, fold_mul(share, fold_sub(p, c))) for c, p in zip(com, payload_pos))
    own = parallel_axis(mass, tuple(fold_sub(c, cn) for c, cn in zip(com, com_new)))
    load = parallel_axis(payload_mass, tuple(fold_sub(p, cn) for p, cn in zip(payload_pos, com_new)))
    out = tuple(fold_add(fold_add(i, a), b) for i, a, b in zip(inertia, own, load))
    if payload_inertia is not None:
        out = tuple(fold_add(i, ip) for i, ip in zip(out, payload_inertia))
    return total, com_new, out


def add_point_mass(mass, com, inertia, payload_mass, payload_pos, payload_inertia=None, xp=np):
    """Link 6 with the payload: (mass' kg, com' (3,) m, inertia' (6,) kg m^2 about com').

    mass, com, inertia: link 6's (scalar, (3,), (6,)); payload_mass (kg, scalar, may be 0);
    payload_pos (3,) m in link 6's frame; payload_inertia (6,) about its centre or None (a point).
    xp: the array namespace of the results (numpy or jax.numpy).
    """
    split = lambda v, n: tuple(v[i] for i in range(n))
    com, inertia, payload_pos = xp.asarray(com), xp.asarray(inertia), xp.asarray(payload_pos)
    extra = None if payload_inertia is None else split(xp.asarray(payload_inertia), 6)
    total, com_new, out = link_with_point_mass((mass, split(com, 3), split(inertia, 6)), payload_mass,
                                               split(payload_pos, 3), extra)
    return total, xp.stack([xp.asarray(c) for c in com_new]), xp.stack([xp.asarray(c) for c in out])
