"""One BLAS thread for a stretch of numpy work (:func:`one_blas_thread`).

numpy's OpenBLAS runs every product and LAPACK call on all cores.  For small operands (a 151 x 151 ``eigh``, a
``[151, 64] @ [64, 64]`` product) waking the other threads costs more than the work, and on a loaded machine
far more: on the 2-core CI machine at load average 10, ``np.linalg.eigh`` of a 151 x 151 matrix took 0.56 s
with OpenBLAS's two threads and 0.005 s with one (``OPENBLAS_NUM_THREADS=1``).  A pipeline whose other core
has its own work (hashing a store while the next view decodes) also wants its products on one thread.  The
limit is process-wide while it holds (threadpoolctl), so other threads' products run on one thread too.
"""

from __future__ import annotations

from contextlib import contextmanager

from threadpoolctl import threadpool_limits

__all__ = ["one_blas_thread"]


@contextmanager
def one_blas_thread():
    """Limit numpy's BLAS (and LAPACK) to one thread inside the ``with`` block, restored on the way out."""
    with threadpool_limits(limits=1, user_api="blas"):
        yield
