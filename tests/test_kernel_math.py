"""sim.kernel_math: the kernel's float32 elementary functions, rewritten in its jaxpr.

The native variant (PTX approximations) only exists inside a GPU kernel; here the emulated one is
checked against the accurate functions, with the rewrite reaching into a scan and jnp.where's jit,
float64 left alone, and the native one lowered for CUDA.
"""

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from alssa_jax.config import ConfigError, SimConfig
from alssa_jax.kernel_math import fast_math, kernel_body

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
from kernel_sass import kernel_ttir  # noqa: E402


def _laws(x):
    """Every rewritten op, inside a time loop, with a literal and a traced divisor."""
    def step(k, c):
        t = k.astype(c.dtype) * 0.01
        y = (jnp.exp(-c * c) + jnp.log(1.0 + c * c) + jnp.tanh(3.0 * c) + jnp.sin(c + t)
             + jnp.cos(2.0 * c) + c / 7.0 + 1.0 / (2.0 + c * c))
        return jnp.where(c > 0, 0.3 * y, -0.2 * y)
    return jax.lax.fori_loop(0, 5, step, x)


def _primitives(fn, x):
    names = set()

    def walk(jaxpr):
        for eqn in jaxpr.eqns:
            names.add(eqn.primitive.name)
            for p in eqn.params.values():
                for sub in (p if isinstance(p, tuple) else (p,)):
                    if hasattr(sub, "jaxpr"):
                        walk(getattr(sub, "jaxpr", sub))
    walk(jax.make_jaxpr(fn)(x).jaxpr)
    return names


def test_emulated_fast_math_matches_the_accurate_functions():
    x = jnp.asarray(np.linspace(-3.0, 3.0, 101), jnp.float32)
    fast = jax.jit(fast_math(_laws, native=False))(x)
    ref = jax.jit(_laws)(x)
    assert fast.dtype == jnp.float32
    np.testing.assert_allclose(fast, ref, rtol=2e-6, atol=2e-6)
    # the rewrite reached the loop body: no exp or tanh left in it (log stays in the emulation: jnp.log2)
    names = _primitives(fast_math(_laws, native=False), x)
    assert "scan" in names and not {"exp", "tanh"} & names
    assert "exp2" in names


def test_tanh_and_exp_at_the_extremes_and_non_finite_values_propagate():
    x = jnp.asarray([-1e4, -50.0, -1e-8, 0.0, 1e-8, 50.0, 1e4, np.inf, -np.inf, np.nan], jnp.float32)
    tanh = np.asarray(fast_math(jnp.tanh, native=False)(x))
    np.testing.assert_allclose(tanh[:7], np.tanh(np.asarray(x[:7])), atol=2e-7)
    assert tanh[7] == 1.0 and tanh[8] == -1.0 and np.isnan(tanh[9])
    exp = np.asarray(fast_math(jnp.exp, native=False)(x))
    assert exp[6] == np.inf and exp[0] == 0.0 and np.isnan(exp[9])
    log = np.asarray(fast_math(jnp.log, native=False)(jnp.asarray([0.0, -1.0, 2.0], jnp.float32)))
    assert log[0] == -np.inf and np.isnan(log[1]) and abs(log[2] - np.log(2.0)) < 1e-7


def test_float64_is_left_alone():
    with jax.enable_x64(True):
        x = jnp.asarray(np.linspace(-3.0, 3.0, 11))
        np.testing.assert_array_equal(fast_math(_laws, native=False)(x), _laws(x))
        assert "exp" in _primitives(fast_math(_laws, native=False), x)


def test_accurate_is_the_function_itself_and_bad_values_are_refused():
    assert kernel_body(_laws, "accurate", native=True) is _laws
    with pytest.raises(ValueError, match="sim.kernel_math: allowed fast, accurate"):
        kernel_body(_laws, "quick", native=False)
    for bad in ("quick", 1, None):
        with pytest.raises(ConfigError, match="sim.kernel_math"):
            SimConfig(kernel_math=bad)


def test_native_fast_math_lowers_to_ptx_approximations():
    """The float32 kernel with kernel_math = fast, built for CUDA on this host: the PTX
    approximations are in its Triton IR, libdevice's accurate exp is not."""
    text = kernel_ttir("float32", "euler", "alssa_rbftsm", 1, False, "fast")
    for op in ("lg2.approx.ftz.f32", "rcp.approx.ftz.f32", "sin.approx.ftz.f32", "cos.approx.ftz.f32"):
        assert op in text, op
    assert "__nv_expf" not in text and "__nv_logf" not in text and "__nv_tanhf" not in text
    accurate = kernel_ttir("float32", "euler", "alssa_rbftsm", 1, False, "accurate")
    assert "__nv_expf" in accurate and "approx" not in accurate
