"""alssa_jax.functions: the shifted test functions of the optimiser comparison."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from alssa_jax import functions
from alssa_jax.functions import BOX, FUNCTIONS, get_function, shift


@pytest.mark.parametrize("name", sorted(FUNCTIONS))
def test_minimum_zero_at_the_shift_and_positive_elsewhere(name):
    jax.config.update("jax_enable_x64", True)
    fn, dim = get_function(name), 10
    o = shift(dim)
    assert np.all(np.abs(o) <= 3.0) and np.all(o > BOX[0]) and np.all(o < BOX[1])
    assert abs(o).min() > 1e-3                       # away from the origin on every coordinate
    x = np.random.default_rng(1).uniform(*BOX, size=(64, dim))
    values = np.asarray(fn(jnp.asarray(np.vstack([o, x]))))
    assert values.shape == (65,)
    assert abs(values[0]) < 1e-12
    assert np.all(values[1:] > 1e-6)
    assert float(fn(jnp.zeros((1, dim)))[0]) > 1e-3  # the origin is not the optimum


def test_textbook_values_at_known_offsets():
    """Values at z = x - o of the textbook forms (D = 4)."""
    jax.config.update("jax_enable_x64", True)
    dim = 4
    o = jnp.asarray(shift(dim))
    ones = (o + 1.0)[None]
    assert float(functions.sphere(ones)[0]) == pytest.approx(4.0)
    assert float(functions.rastrigin(ones)[0]) == pytest.approx(4.0)      # 10 D + D (1 - 10)
    assert float(functions.rosenbrock((o - 1.0)[None])[0]) == pytest.approx(3.0)   # y = 0: D - 1
    half = float(functions.ackley((o + 0.5)[None])[0])
    assert half == pytest.approx(-20 * np.exp(-0.1) - np.exp(-1.0) + 20 + np.e)   # r = 0.5, cos(pi z) = -1


def test_unknown_function_is_named():
    with pytest.raises(ValueError, match="unknown test function 'griewank'; allowed: sphere"):
        get_function("griewank")
