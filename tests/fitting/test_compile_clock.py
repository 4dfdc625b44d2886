"""The compile clock: jax compilation inside a block, so fit times can be reported without it."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from btfbench.fitting.compile_clock import compile_clock


def _fresh_function():
    # A new function object each call: jit cannot reuse an earlier compilation of it.
    return jax.jit(lambda x: jnp.sin(x) * jnp.cos(x) + x ** 3)


def test_first_call_compiles_and_second_does_not():
    fn = _fresh_function()
    x = jnp.ones((17, 3))
    with compile_clock() as first:
        fn(x).block_until_ready()
    with compile_clock() as second:
        fn(x).block_until_ready()
    assert first.seconds > 0.0
    assert second.seconds == 0.0


def test_nested_clocks_both_count_and_leave_cleanly():
    with compile_clock() as outer:
        with compile_clock() as inner:
            _fresh_function()(jnp.ones(5)).block_until_ready()
        after_inner = inner.seconds
        _fresh_function()(jnp.ones(6)).block_until_ready()
    assert 0.0 < after_inner < outer.seconds
    assert inner.seconds == after_inner  # closed clocks stop counting


def test_fit_record_separates_compile_time():
    from btfbench.data import synthetic
    from btfbench.fitting.driver import fit_btf
    from btfbench.models import get_model

    btf = synthetic.generate("flat", texels=8, seed=0).subset(views=[0, 7], y=slice(0, 2), x=slice(0, 3))
    fit = fit_btf(get_model("klobe", lobes=1), btf)
    assert 0.0 <= fit.record["compile_s"] <= fit.record["fit_wall_s"]
    assert np.isfinite(fit.record["compile_s"])
