import os

# The suite compiles a few hundred small XLA:CPU programs and runs most for milliseconds, so on a
# fresh machine it is compile-bound: LLVM at -O0 without its expensive passes halves XLA's backend
# compile (a refinement gradient 13.3 -> 6.9 s) for the same HLO. (XLA:CPU's loop emitters, which
# cut the rest by half again and make -O0 code 3x faster, are among the shipped flags:
# alssa_jax/_platform.py.) The shipped flags are tested too:
# test_rollout.py::test_shipped_xla_optimisation_gives_the_same_metrics. Set
# ALSSA_JAX_TEST_FULL_OPT=1 to run the whole suite at the shipped level.
TEST_XLA_FLAGS = "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"
if not os.environ.get("ALSSA_JAX_TEST_FULL_OPT") and TEST_XLA_FLAGS not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {TEST_XLA_FLAGS}".strip()

import alssa_jax  # noqa: E402,F401  (sets the XLA:CPU flags before JAX starts)
import pytest  # noqa: E402

import dataclasses  # noqa: E402

from alssa_jax import auto  # noqa: E402
from alssa_jax.config import AUTO, Config, PlantConfig, SimConfig  # noqa: E402

# The suite was written against the explicit reference path, which were the [sim] defaults before
# "auto" (backend mjx, executor scan, float64): in-process tests that leave a key "auto" keep it.
# test_auto.py tests the host resolution itself (HOST_RESOLVE); CLI subprocesses use it too.
REFERENCE_SIM = {"backend": "mjx", "executor": "scan", "precision": "float64"}
HOST_RESOLVE = auto.resolve


def _reference_resolve(cfg: Config):
    sim = cfg.sim
    fixed = {k: v for k, v in REFERENCE_SIM.items() if getattr(sim, k) == AUTO}
    resolved = cfg.replace(sim=dataclasses.replace(sim, **fixed)) if fixed else cfg
    s = resolved.sim
    return resolved, auto.Resolution(s.backend, s.executor, s.precision,
                                     "tests: the reference path" if fixed else "explicit")


auto.resolve = _reference_resolve

PAPER_INITIAL = [2.0, 0.4, 0.5, 0.5, 0.5, 0.5]
PAPER_TUNED = [2.7, 1.8, 0.1, 0.8, 1.4, 1.5]


@pytest.fixture(scope="session")
def short_cfg() -> Config:
    """The paper's scenario over 0.5 s."""
    return Config(sim=SimConfig(horizon=0.5))


@pytest.fixture(scope="session")
def perfect_cfg() -> Config:
    """Perfect nominal model, no friction, no disturbance, 4 s."""
    return Config(sim=SimConfig(horizon=4.0),
                  plant=PlantConfig(viscous_friction=0.0, coulomb_friction=0.0,
                                    disturbance_amplitude=0.0, model_scale=1.0))


def three_scenarios(engine):
    """engine's scenario as a batch of 3 distinct ones (initial state, disturbance, model error)."""
    import jax.numpy as jnp

    scen = engine.scenario()
    dtype = scen.initial_position.dtype
    return scen._replace(initial_position=jnp.stack([scen.initial_position, -scen.initial_position,
                                                     0 * scen.initial_position]),
                         initial_velocity=jnp.zeros((3, 6), dtype),
                         disturbance_amplitude=jnp.asarray([0.5, 0.0, 2.0], dtype),
                         model_scale=jnp.asarray([0.8, 1.0, 0.5], dtype))


def assert_metrics_close(ref, out, rtol, atol=None):
    """Every Metrics field of out equals ref's: the same divergence flags and finite entries, the
    finite values to rtol and atol (None: rtol x the field's largest |value|, as sums of
    |differences| cancel near zero)."""
    import numpy as np

    assert np.asarray(out.diverged).tolist() == np.asarray(ref.diverged).tolist()
    for field in ref._fields:
        a, b = np.asarray(getattr(ref, field), float), np.asarray(getattr(out, field), float)
        assert a.shape == b.shape, field
        np.testing.assert_array_equal(np.isfinite(a), np.isfinite(b), err_msg=field)
        fin = np.isfinite(a)
        tol = rtol * np.max(np.abs(a[fin]), initial=0.0) if atol is None else atol
        np.testing.assert_allclose(b[fin], a[fin], rtol=rtol, atol=tol, err_msg=field)
