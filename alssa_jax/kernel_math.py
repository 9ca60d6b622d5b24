"""How the one-kernel rollout evaluates float32 elementary functions (`sim.kernel_math`).

A float32 step of the kernel spent nearly half of its GPU instructions inside libdevice's
accurate functions. Per call that is 9 SASS instructions for exp, 26 for log, 22 for tanh, 9 for a
division, and 80 for sin or cos (their rare-argument path included), against 2 to 5 for the GPU's
hardware approximations (sm_90, pip Triton: `benchmarks/kernel_math_sass.py`). A step calls 43
exp, 12 log, 12 tanh, 15 sin or cos and 20 divisions. Its step loop went from 5 217 instructions
to 2 911 (`benchmarks/README.md`).

`fast_math(fn, native=...)` runs fn with each float32 one of those replaced; the laws stay
written once (controllers.py, chain.py, plant.py): what changes is how the kernel evaluates the
elementary functions they call, not what they compute. fn is traced to a jaxpr and re-evaluated
equation by equation, inner jaxprs (the time loop's scan, jnp.where's jit) included:

| float32 op | native (the GPU kernel, PTX) | emulated (Pallas' interpreter, any host) |
|---|---|---|
| exp x | exp2(x log2 e): one ex2.approx | the same |
| log x | lg2.approx.ftz(x) ln 2 | log2(x) ln 2 |
| tanh x | 1 - 2 rcp.approx.ftz(1 + exp2(2 x log2 e)) | the same with 1 / y |
| sin x, cos x | sin.approx.ftz, cos.approx.ftz | sin, cos |
| x / c, c a literal | x (1 / c) | the same |
| x / y | x rcp.approx.ftz(y) | x (1 / y) |

The hardware's errors (PTX ISA): ex2 2 ulp, lg2 and rcp about 1 ulp (denormals flushed to 0),
sin and cos 2^-20.9 absolute on [-pi, pi]. tanh so written is exact to about 1e-7 absolute, not
relative (tanh(1e-4) has a relative error of about 6e-4: what a torque term sees is the absolute
one). Non-finite values still propagate (exp2(inf) = inf, rcp(inf) = 0, lg2(0) = -inf), so the
divergence test is unchanged. float64 (and every other dtype) passes through untouched: the
hardware approximations are float32 only, and the float64 kernel is the accurate one.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from jax.extend.core import ClosedJaxpr, Literal

from .registry import KERNEL_MATH

LOG2E = 1.0 / math.log(2.0)
LN2 = math.log(2.0)


def _ptx(op: str):
    """x -> the PTX instruction `op` applied to float32 x (on the GPU kernel only)."""
    from jax.experimental.pallas import triton as pl_triton

    def apply(x):
        shape = jnp.shape(x)
        x = jnp.reshape(x, (1,)) if not shape else x   # Triton's inline asm takes tensors only
        (y,) = pl_triton.elementwise_inline_asm(
            f"{op} $0, $1;", args=[x], constraints="=r,r", pack=1,
            result_shape_dtypes=[jax.ShapeDtypeStruct(x.shape, x.dtype)])
        return jnp.reshape(y, shape)
    return apply


def _functions(native: bool) -> dict:
    """Primitive name -> its float32 replacement, fn(*inputs, literal divisor or None)."""
    if native:
        lg2, rcp = _ptx("lg2.approx.ftz.f32"), _ptx("rcp.approx.ftz.f32")
        sin, cos = _ptx("sin.approx.ftz.f32"), _ptx("cos.approx.ftz.f32")
    else:
        lg2, rcp, sin, cos = jnp.log2, lambda y: 1.0 / y, jnp.sin, jnp.cos

    def div(x, y, literal):
        if literal is not None:
            return x * (1.0 / float(literal))      # a Python float: a literal, not a constant
        return x * rcp(y)

    return {
        "exp": lambda x, _: jnp.exp2(x * LOG2E),
        "log": lambda x, _: lg2(x) * LN2,
        "tanh": lambda x, _: 1.0 - 2.0 * rcp(1.0 + jnp.exp2(x * (2.0 * LOG2E))),
        "sin": lambda x, _: sin(x),
        "cos": lambda x, _: cos(x),
        "div": div,
    }


_INLINE = ("pjit", "jit", "closed_call", "core_call")


def _is_float32(var) -> bool:
    return getattr(var.aval, "dtype", None) == jnp.float32


def _eval(jaxpr, consts, args, table):
    """jaxpr's outputs on args, each float32 op in `table` replaced (inner jaxprs as well)."""
    env = {}
    read = lambda v: v.val if isinstance(v, Literal) else env[v]
    env.update(zip(jaxpr.constvars, consts))
    env.update(zip(jaxpr.invars, args))
    for eqn in jaxpr.eqns:
        ins = [read(v) for v in eqn.invars]
        name = eqn.primitive.name
        if name in table and all(_is_float32(v) for v in eqn.outvars):
            literal = eqn.invars[1].val if name == "div" and isinstance(eqn.invars[1], Literal) else None
            outs = [table[name](*ins, literal)]
        elif name in _INLINE:
            inner = eqn.params.get("jaxpr", eqn.params.get("call_jaxpr"))
            if isinstance(inner, ClosedJaxpr):
                outs = _eval(inner.jaxpr, inner.consts, ins, table)
            else:
                outs = _eval(inner, (), ins, table)
        else:
            params = {k: _rewrite_param(p, table) for k, p in eqn.params.items()}
            outs = eqn.primitive.bind(*ins, **params)
            if not eqn.primitive.multiple_results:
                outs = [outs]
        for v, x in zip(eqn.outvars, outs):
            env[v] = x
    return [read(v) for v in jaxpr.outvars]


def _rewrite_param(p, table):
    """An equation parameter with its jaxprs (a scan's body, a cond's branches) rewritten."""
    if isinstance(p, ClosedJaxpr):
        avals = [jax.ShapeDtypeStruct(a.shape, a.dtype) for a in p.in_avals]
        new = jax.make_jaxpr(lambda *a: _eval(p.jaxpr, p.consts, a, table))(*avals)
        if new.consts and not p.consts:
            raise NotImplementedError("kernel_math: a rewritten inner jaxpr captured constants")
        return new
    if isinstance(p, tuple) and p and all(isinstance(x, ClosedJaxpr) for x in p):
        return tuple(_rewrite_param(x, table) for x in p)
    return p


def fast_math(fn, *, native: bool):
    """fn with its float32 exp, log, tanh, sin, cos and divisions evaluated the fast way.

    native: the GPU kernel's PTX approximations (only inside a Pallas Triton kernel); False:
    their emulation on any platform (the same formulas, the host's functions where the GPU's
    are single instructions). fn: arrays (pytrees) -> a pytree of arrays.
    """
    table = _functions(native)

    def wrapped(*args):
        closed, shape = jax.make_jaxpr(fn, return_shape=True)(*args)
        flat = jax.tree_util.tree_leaves(args)
        out = _eval(closed.jaxpr, closed.consts, flat, table)
        return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(shape), out)

    return wrapped


def kernel_body(fn, mode: str, *, native: bool):
    """fn as the kernel evaluates it under sim.kernel_math = mode ("accurate": fn itself)."""
    if mode not in KERNEL_MATH:
        raise ValueError(f"sim.kernel_math: allowed {', '.join(KERNEL_MATH)}, got {mode!r}")
    return fn if mode == "accurate" else fast_math(fn, native=native)


__all__ = ["fast_math", "kernel_body", "KERNEL_MATH"]
