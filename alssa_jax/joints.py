"""The joint axis in two layouts, so that every law is written once (controllers, plant, metrics).

- array layout: joints are the last axis of an array, (..., 6); the mass matrix is (..., 6, 6) and
  RBF weights (..., m, 6). Used by the `lax.scan` executor (jax) and the MuJoCo C peer (numpy).
- per-joint layout: a `PerJoint` holds one array per joint (each (block,) in the one-kernel
  rollout), because Triton tensors must have power-of-two shapes and a joint axis of 6 has none.
  The mass matrix is a PerJoint of PerJoint rows; RBF weights a tuple over centres of PerJoint.
- lane layout: a `Lanes` holds one (block, 8) tile, joint j in lane j, lanes 6 and 7 padding
  (the multi-lane kernel, `sim.kernel_lanes = 8`: one GPU thread per joint of a rollout).
  Per-rollout values are (block, 1) columns, which broadcast across the lanes. The mass matrix
  is a PerJoint of PerJoint rows of (block, 1) columns (the chain dynamics stay scalar); RBF
  weights a tuple over centres of Lanes; a concatenation a tuple of Lanes. Every reduction
  masks the padding lanes, and every Lanes built from columns or constants has 0 there.

A law uses elementwise arithmetic and the namespace `xp_of(x)` (abs, sign, tanh, exp, log, where,
maximum, minimum, zeros_like), `switching_sign` for the sgn of a switching term, plus the few reductions over joints below (`matvec`, `joint_sum`,
`joint_all`, `concat`, `rbf_features`, `rbf_output`, `rbf_update`, `joint_constants`), each
implemented here once per layout. Products with Python-float constants are folded at trace time (`fold_mul` and friends), so
a constant 0 or 1 of the chain dynamics costs nothing in either layout.
"""

from __future__ import annotations

import contextlib
import contextvars
import functools
import operator
from functools import reduce
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .types import NUM_JOINTS, array_namespace

# -- scalar arithmetic with trace-time constant folding ---------------------------------------


def is_const(x) -> bool:
    """A Python number: a model constant, folded at trace time."""
    return isinstance(x, (int, float))


def fold_mul(a, b):
    if is_const(a) and is_const(b):
        return float(a) * float(b)
    if is_const(b):
        a, b = b, a
    if is_const(a):
        if a == 0.0:
            return 0.0
        if a == 1.0:
            return b
        if a == -1.0:
            return -b
        return b * float(a)
    return a * b


def fold_add(a, b):
    if is_const(a) and is_const(b):
        return float(a) + float(b)
    if is_const(a) and a == 0.0:
        return b
    if is_const(b) and b == 0.0:
        return a
    return a + b


def fold_neg(a):
    return -float(a) if is_const(a) else -a


def fold_sub(a, b):
    if is_const(b) and b == 0.0:
        return a
    if is_const(a) and a == 0.0:
        return fold_neg(b)
    if is_const(a) and is_const(b):
        return float(a) - float(b)
    return a - b


def fold_sum(*terms):
    return reduce(fold_add, terms, 0.0)


# -- the per-joint layout -----------------------------------------------------------------------


class PerJoint:
    """A joint-indexed vector stored as one value per joint (arrays, Python floats or PerJoint).

    Arithmetic and comparisons act per joint, broadcasting any other operand (a scalar or a
    (block,) array) to every joint. A pytree whose leaves are the items.
    """
    __slots__ = ("items",)
    __array_priority__ = 1000       # numpy scalars defer to PerJoint's reflected operators

    def __init__(self, items):
        self.items = tuple(items)

    def __len__(self):
        return len(self.items)

    def __getitem__(self, i):
        return self.items[i]

    def __repr__(self):
        return f"PerJoint({list(self.items)!r})"


def _map(fn, *args):
    """fn per joint over the PerJoint args, broadcasting the others."""
    n = next(len(a) for a in args if isinstance(a, PerJoint))
    return PerJoint(fn(*(a.items[i] if isinstance(a, PerJoint) else a for a in args))
                    for i in range(n))


def _binary(op):
    return (lambda self, other: _map(op, self, other),
            lambda self, other: _map(op, other, self))


def _install_operators(cls, pair, add=operator.add, sub=operator.sub, mul=operator.mul):
    """cls's arithmetic and logical operators (and their reflections) and comparisons from
    pair(op) -> (forward, reflected); add/sub/mul may be the constant-folding versions."""
    for name, op in (("add", add), ("sub", sub), ("mul", mul), ("truediv", operator.truediv),
                     ("pow", operator.pow), ("and", operator.and_), ("or", operator.or_)):
        fwd, rev = pair(op)
        setattr(cls, f"__{name}__", fwd)
        setattr(cls, f"__r{name}__", rev)
    for name, op in (("lt", operator.lt), ("le", operator.le), ("gt", operator.gt),
                     ("ge", operator.ge)):
        setattr(cls, f"__{name}__", pair(op)[0])


_install_operators(PerJoint, _binary, fold_add, fold_sub, fold_mul)
PerJoint.__neg__ = lambda self: _map(fold_neg, self)
PerJoint.__invert__ = lambda self: _map(operator.invert, self)

jax.tree_util.register_pytree_node(PerJoint, lambda p: (p.items, None), lambda _, items: PerJoint(items))


class _PerJointNamespace:
    """The array functions the laws use, applied per joint (recursing into nested PerJoint)."""

    def __getattr__(self, name):
        def fn(*args):
            if any(isinstance(a, PerJoint) for a in args):
                return _map(fn, *args)
            return getattr(array_namespace(*args), name)(*args)
        return fn


PER_JOINT = _PerJointNamespace()


# -- the lane layout ----------------------------------------------------------------------------

LANE_WIDTH = 8      # lanes of a Lanes tile: the joints, padded to a power of two


class Lanes:
    """A joint vector as one (block, LANE_WIDTH) tile: joint j in lane j, the rest padding.

    Arithmetic and comparisons act lane-wise, broadcasting a Python number or a per-rollout
    (block, 1) column across the lanes. A pytree whose one leaf is the tile.
    """
    __slots__ = ("value",)
    __array_priority__ = 1000

    def __init__(self, value):
        self.value = value

    def __repr__(self):
        return f"Lanes({self.value!r})"

    @property
    def dtype(self):
        return self.value.dtype

    def lane(self):
        """The lane index of every element, int32 (block, LANE_WIDTH)."""
        return jax.lax.broadcasted_iota(jnp.int32, self.value.shape, self.value.ndim - 1)

    def valid(self):
        """True on the joints' lanes, (block, LANE_WIDTH)."""
        return self.lane() < NUM_JOINTS

    def joint(self, j: int):
        """Joint j as a per-rollout column (block, 1): a masked sum over the lanes."""
        zero = jnp.zeros((), self.value.dtype)
        return jnp.sum(jnp.where(self.lane() == j, self.value, zero), axis=-1, keepdims=True)

    def joints(self) -> list:
        """Every joint as a column (block, 1)."""
        return [self.joint(j) for j in range(NUM_JOINTS)]

    def from_joints(self, items) -> "Lanes":
        """Lanes shaped like self from per-joint columns (block, 1) or Python floats; padding 0."""
        lane = self.lane()
        out = jnp.zeros(self.value.shape, self.value.dtype)
        for j in reversed(range(len(items))):
            x = items[j]
            x = jnp.asarray(x, self.value.dtype) if is_const(x) else x
            out = jnp.where(lane == j, x, out)
        return Lanes(out)


def _unlane(x):
    return x.value if isinstance(x, Lanes) else x


def _lane_binary(op):
    return (lambda self, other: Lanes(op(self.value, _unlane(other))),
            lambda self, other: Lanes(op(_unlane(other), self.value)))


_install_operators(Lanes, _lane_binary)
Lanes.__neg__ = lambda self: Lanes(-self.value)
Lanes.__invert__ = lambda self: Lanes(~self.value)

jax.tree_util.register_pytree_node(Lanes, lambda x: ((x.value,), None), lambda _, v: Lanes(v[0]))


class _LanesNamespace:
    """jax.numpy on the tiles: a function of Lanes arguments returns Lanes."""

    def __getattr__(self, name):
        fn = getattr(jnp, name)

        def call(*args):
            out = fn(*(_unlane(a) for a in args))
            return Lanes(out) if any(isinstance(a, Lanes) for a in args) else out
        return call


LANES = _LanesNamespace()


def xp_of(*xs):
    """The namespace for the laws: PER_JOINT for PerJoint inputs, LANES for Lanes, else numpy or
    jax.numpy."""
    if any(isinstance(x, PerJoint) for x in xs):
        return PER_JOINT
    if any(isinstance(x, Lanes) for x in xs):
        return LANES
    return array_namespace(*xs)


# -- the sgn of a switching term, with a smooth tangent for the gradient pass -------------------

_SURROGATE_EPS = contextvars.ContextVar("switching_sign_surrogate_eps", default=0.0)


@contextlib.contextmanager
def sign_surrogate(eps: float):
    """Code traced inside differentiates `switching_sign` as tanh(x / eps) (eps > 0; 0 = off).

    Read at trace time: wrap the tracing of the gradient pass (refine.py), not a call of an
    already compiled function. Forward values are unchanged (the primal stays sgn(x)).
    """
    if not eps >= 0:
        raise ValueError(f"sign_surrogate: eps must be >= 0, got {eps!r}")
    token = _SURROGATE_EPS.set(float(eps))
    try:
        yield
    finally:
        _SURROGATE_EPS.reset(token)


@functools.partial(jax.custom_jvp, nondiff_argnums=(1,))
def smooth_tangent_sign(x, eps: float):
    """sgn(x) whose tangent is that of tanh(x / eps): d/dx = (1 - tanh(x / eps)^2) / eps."""
    return jnp.sign(x)


@smooth_tangent_sign.defjvp
def _smooth_tangent_sign_jvp(eps, primals, tangents):
    (x,), (dx,) = primals, tangents
    th = jnp.tanh(x / eps)
    return jnp.sign(x), dx * ((1.0 - th * th) / eps)


def switching_sign(x):
    """sgn(x) of a switching term (eq. 21's robust term, the sgn reaching laws, Coulomb friction),
    in either layout. Inside `sign_surrogate(eps)` a JAX trace gets `smooth_tangent_sign`."""
    if isinstance(x, PerJoint):
        return _map(switching_sign, x)
    if isinstance(x, Lanes):
        return Lanes(switching_sign(x.value))
    xp = array_namespace(x)
    eps = _SURROGATE_EPS.get()
    if eps > 0 and xp is not np:
        return smooth_tangent_sign(x, eps)
    return xp.sign(x)


def dtype_of(x):
    """The floating dtype of a joint vector in either layout."""
    while isinstance(x, PerJoint):
        x = x.items[0]
    return x.dtype   # Lanes: its tile's


# -- reductions over the joint axis, one implementation per layout ---------------------------


def false_like(x):
    """A per-rollout False: () for an array x (6,), (block,) for a PerJoint of (block,) items."""
    if isinstance(x, PerJoint):
        item = x.items[0]
        return item < item
    if isinstance(x, Lanes):
        return jnp.zeros((*x.value.shape[:-1], 1), bool)
    return array_namespace(x).zeros(x.shape[:-1], bool)


def matvec(mat, vec):
    """M v over the joint axis: mat (..., n, n), vec (..., n) -> (..., n)."""
    if isinstance(vec, PerJoint):
        return PerJoint(fold_sum(*(fold_mul(row[j], vec[j]) for j in range(len(vec))))
                        for row in mat.items)
    if isinstance(vec, Lanes):      # mat: PerJoint rows of columns; the product on columns
        v = vec.joints()
        return vec.from_joints([fold_sum(*(fold_mul(row[j], v[j]) for j in range(len(v))))
                                for row in mat.items])
    # multiply-and-sum rather than einsum: on a GPU a batched 6x6 dot_general is a cuBLAS call
    # of its own, while this fuses with the surrounding elementwise work.
    return (mat * vec[..., None, :]).sum(-1)


def joint_sum(x):
    """sum over joints: (..., n) -> (...)."""
    if isinstance(x, PerJoint):
        return sum(x.items[1:], x.items[0])
    if isinstance(x, Lanes):
        zero = jnp.zeros((), x.value.dtype)
        return jnp.sum(jnp.where(x.valid(), x.value, zero), axis=-1, keepdims=True)
    return x.sum(-1)


def joint_all(x):
    """logical and over joints: (..., n) bool -> (...)."""
    if isinstance(x, PerJoint):
        return reduce(operator.and_, x.items)
    if isinstance(x, Lanes):        # a min over int lanes (Pallas' Triton has no and-reduction)
        ok = jnp.where(x.value | ~x.valid(), 1, 0).astype(jnp.int32)
        return jnp.min(ok, axis=-1, keepdims=True) > 0
    return array_namespace(x).all(x, axis=-1)


def concat(a, b):
    """(..., n), (..., k) -> (..., n + k). Lanes: the tuple (a, b)."""
    if isinstance(a, PerJoint):
        return PerJoint(a.items + b.items)
    if isinstance(a, Lanes):
        return (a, b)
    return array_namespace(a, b).concatenate([a, b], axis=-1)


def broadcast_joints(x, like):
    """A per-rollout value x (...) on every joint of like (..., 6)."""
    if isinstance(like, PerJoint):
        return PerJoint((x,) * len(like))
    if isinstance(like, Lanes):
        return Lanes(jnp.where(like.valid(), x, jnp.zeros((), like.value.dtype)))
    xp = array_namespace(like, x)
    return xp.asarray(x, dtype=like.dtype)[..., None] * xp.ones(like.shape[-1:], like.dtype)


def per_rollout(x, like):
    """A per-rollout value x (...) shaped to broadcast against like (..., 6)."""
    if isinstance(like, (PerJoint, Lanes)):     # Lanes: x is a (block, 1) column already
        return x
    return array_namespace(x, like).asarray(x)[..., None]


def rbf_features(x, centres, width):
    """Eq. 14: h_j = exp(-||x - c_j 1||^2 / (2 b^2)); x (..., n) -> h (..., m).

    The centres c_j are scalars, so ||x - c_j 1||^2 = S - 2 c_j T + n c_j^2 with S = sum_k x_k^2 and
    T = sum_k x_k: two sums serve all m centres (a step's 12 x 13 differences were about 300
    GPU instructions). Per-joint layout: h is a tuple over the m centres; lane layout (x a tuple of
    Lanes): a tuple of (block, 1) columns.
    """
    a = -0.5 / width ** 2

    def exponent(S, T, n, c):           # -||x - c 1||^2 / (2 b^2)
        c = float(c)
        return a * S + (-2.0 * a * c) * T + a * n * c * c

    if isinstance(x, tuple):
        valid, zero = x[0].valid(), jnp.zeros((), x[0].value.dtype)
        lane_sum = lambda v: jnp.sum(jnp.where(valid, v, zero), axis=-1, keepdims=True)
        S = lane_sum(sum(p.value * p.value for p in x))
        T = lane_sum(sum(p.value for p in x))
        return tuple(jnp.exp(exponent(S, T, NUM_JOINTS * len(x), c)) for c in centres)
    if isinstance(x, PerJoint):
        xp = xp_of(x.items[0])
        S = sum((xk * xk for xk in x.items), 0.0)
        T = sum(x.items, 0.0)
        return tuple(xp.exp(exponent(S, T, len(x.items), c)) for c in centres)
    xp = array_namespace(x)
    S, T = xp.sum(x * x, axis=-1)[..., None], xp.sum(x, axis=-1)[..., None]
    c = xp.asarray(centres, dtype=x.dtype)
    n = x.shape[-1]
    return xp.exp(a * S + (-2.0 * a) * c * T + (a * n) * c * c)


def rbf_output(weights, h):
    """Eq. 16: f_hat = W^T h; weights (..., m, 6), h (..., m) -> (..., 6)."""
    if isinstance(h, tuple) and isinstance(weights[0], Lanes):
        return sum((w * hc for w, hc in zip(weights, h)), 0.0)
    if isinstance(h, tuple):
        return PerJoint(sum((w[i] * hc for w, hc in zip(weights, h)), 0.0)
                        for i in range(len(weights[0])))
    return (weights * h[..., :, None]).sum(-2)


def rbf_step(weights, h, s, rate):
    """W + rate h s^T; weights (..., m, 6), h (..., m), s (..., 6)."""
    if isinstance(h, tuple) and isinstance(s, Lanes):
        return tuple(w + (rate * hc) * s for w, hc in zip(weights, h))
    if isinstance(h, tuple):
        return tuple(PerJoint(w[i] + (rate * hc) * s[i] for i in range(len(s)))
                     for w, hc in zip(weights, h))
    return weights + (rate * h)[..., :, None] * s[..., None, :]


def rbf_zeros(num_centres: int, like):
    """W_hat(0) = 0 in like's layout: (..., m, 6) for an array like (..., 6)."""
    if isinstance(like, (PerJoint, Lanes)):
        zero = xp_of(like).zeros_like(like)
        return tuple(zero for _ in range(num_centres))
    xp = array_namespace(like)
    return xp.zeros((*like.shape[:-1], num_centres, like.shape[-1]), like.dtype)


def per_joint(x: Any, n: int = NUM_JOINTS) -> PerJoint:
    """The per-joint layout of an array whose joints are axis 0: (n, ...) -> PerJoint of (...)."""
    return PerJoint(x[i] for i in range(n))


def joint_constants(values, like):
    """Per-joint constants (n Python floats) in like's layout: a PerJoint of floats (folded at
    trace time), or an (n,) array in like's namespace and dtype."""
    if isinstance(like, PerJoint):
        return PerJoint(float(v) for v in values)
    if isinstance(like, Lanes):
        return like.from_joints([float(v) for v in values])
    return array_namespace(like).asarray(values, dtype=like.dtype)
