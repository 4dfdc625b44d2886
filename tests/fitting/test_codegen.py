"""The compile options of the often-compiled programs (:mod:`btfbench.fitting.codegen`)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from btfbench.fitting import codegen


def test_options_apply_here_and_can_be_switched_off(monkeypatch):
    assert codegen.fast_compile_options() == codegen.FAST_COMPILE  # the pinned jax accepts them
    monkeypatch.setenv("BTFBENCH_FAST_COMPILE", "0")
    assert codegen.fast_compile_options() == {}


def test_a_program_compiled_with_them_computes_the_same_function():
    """Both decorator forms; the option is accepted by this jaxlib's compiler (a compile error would raise), and
    the values agree with XLA's defaults to float32 round-off."""
    def f(x, n):
        return jnp.sum(jnp.exp(jnp.log(x) * n), axis=0)

    fast = codegen.fast_compile_jit(f, static_argnames=("n",))
    also = codegen.fast_compile_jit(static_argnames=("n",))(f)
    x = jnp.asarray(np.random.default_rng(0).uniform(0.1, 1.0, (81, 64)), jnp.float32)
    want = jax.jit(f, static_argnames=("n",))(x, n=7)
    np.testing.assert_allclose(np.asarray(fast(x, n=7)), np.asarray(want), rtol=1e-5)
    np.testing.assert_array_equal(np.asarray(also(x, n=7)), np.asarray(fast(x, n=7)))
