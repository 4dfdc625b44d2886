"""Host arrays onto the device without a compile per shape.

In jax 0.10 ``jnp.asarray(numpy_array)`` (and ``jnp.array``) runs a small jitted ``stage`` program, compiled
once per shape and dtype, and a cold ``btfbench run quick`` would compile over a hundred of them
(``JAX_LOG_COMPILES=1`` shows them; its fits, scores and studies hand chunks of many sizes to jax).  ``jax.device_put`` makes the same array (the same values bit for bit, the dtype canonicalised the same
way: float64 to float32 without x64) without compiling anything.  :func:`to_device` is that, for the host
arrays of the hot paths; anything else (a jax array, a Python scalar, whose weak type ``jnp.asarray`` keeps)
goes through ``jnp.asarray`` as before.

As with ``jnp.asarray``, the copy may still be under way when the call returns: do not write into the numpy
array until the result has been used.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["to_device", "pad_rows"]


def to_device(a, dtype=None) -> jax.Array:
    """``jnp.asarray(a, dtype)`` without a compile for a numpy input (module docstring).

    Arguments:
        a: a numpy array or scalar (moved by ``jax.device_put``), or anything ``jnp.asarray`` takes.
        dtype: the dtype to convert to first (None: ``a``'s, canonicalised as jax does).

    Returns:
        The jax array, the same values bit for bit as ``jnp.asarray(a, dtype)``.
    """
    if isinstance(a, (np.ndarray, np.generic)):
        return jax.device_put(a if dtype is None else np.asarray(a, dtype=dtype))
    return jnp.asarray(a, dtype)


def pad_rows(array: np.ndarray, size: int) -> np.ndarray:
    """``array [m, ...]`` (host) extended to ``[size, ...]`` by copies of its last row (itself when ``m == size``):
    the padding of batches to a compiled shape, sliced off afterwards."""
    if array.shape[0] == size:
        return array
    return np.concatenate([array, np.repeat(array[-1:], size - array.shape[0], axis=0)], axis=0)
