"""to_device: jnp.asarray's values and dtypes for host arrays, without compiling a program per shape."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from btfbench.fitting.compile_clock import compile_clock
from btfbench.fitting.transfer import to_device


@pytest.mark.parametrize("dtype", [None, jnp.float32, jnp.int32])
def test_same_array_as_asarray_and_nothing_compiled(rng, dtype):
    host = [rng.standard_normal((37, 5)) * 1e3, rng.integers(-9, 9, (11,)), rng.random(6) > 0.5, np.float64(2.5)]
    if dtype != jnp.int32:  # a subnormal, NaN, infinity, -0 (no integer has them)
        host.append(np.array([1e-40, np.nan, np.inf, -0.0]))
    for a in host:
        with compile_clock() as clock:
            got = to_device(a, dtype)
            got.block_until_ready()
        assert clock.compiles == 0, a.shape
        want = jnp.asarray(a, dtype)
        assert isinstance(got, jax.Array) and got.dtype == want.dtype and got.shape == want.shape
        assert got.weak_type == want.weak_type
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))


def test_other_inputs_go_through_asarray():
    """A Python scalar keeps jnp.asarray's weak type; a jax array is passed on (cast where asked)."""
    assert to_device(3.0).weak_type and jnp.asarray(3.0).weak_type
    x = jnp.arange(4.0)
    assert to_device(x) is x
    assert to_device(x, jnp.int32).dtype == jnp.int32
