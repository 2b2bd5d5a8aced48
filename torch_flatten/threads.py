"""One BLAS thread for NumPy and SciPy while the library works.

The library's NumPy / SciPy linear algebra is sparse or small: the side labels'
eigensolvers, the preconditioner's set-up and solves, the step bound, the metrics.
OpenBLAS splits such calls over its threads for no gain, and each thread then spins
(busy-waits) for a while after the call: a second core's worth of CPU burnt after the
side labels, which on a busy machine or beside other jobs is time taken from them
(``docs/solver.md``, "BLAS threads").  :func:`one_blas_thread` caps the BLAS libraries
(``threadpoolctl``, ``user_api="blas"``) for the length of a call and restores them after.
It also keeps the result independent of the number of cores: above about 200k rows
OpenBLAS splits a matrix-vector product over its threads, which changes its rounding.
torch's own threads (``torch.set_num_threads``) are not touched: the kernels use them,
and their results do not depend on the thread count.
"""
from __future__ import annotations

import contextlib
import functools
import logging
import threading

log = logging.getLogger(__name__)

_lock = threading.Lock()
_controller = None
_depth = 0          # bodies running under the cap, all threads together
_limiter = None


def _blas_controller():
    """The process's BLAS libraries (:class:`threadpoolctl.ThreadpoolController`), found
    on first use, after NumPy and SciPy have loaded them (about 5 ms); ``False`` where
    threadpoolctl is missing (installed without dependencies): then nothing is capped,
    as before the cap (the spin, and maps of 200k tets and more that depend in their
    last bits on the number of cores)."""
    global _controller
    if _controller is None:
        try:
            from threadpoolctl import ThreadpoolController
        except ImportError:
            log.debug("threadpoolctl is not installed: BLAS threads are left as they are")
            _controller = False
        else:
            _controller = ThreadpoolController().select(user_api="blas")
    return _controller


@contextlib.contextmanager
def one_blas_thread():
    """Run the body with every BLAS library of NumPy / SciPy on one thread.

    Counted across threads and nested calls: the first body in sets the cap, the last
    one out restores the limits found before it (two threads' own save-and-restore
    would interleave and could leave the cap on).
    """
    global _depth, _limiter
    with _lock:
        if _depth == 0:
            ctl = _blas_controller()
            _limiter = ctl.limit(limits=1) if ctl else None
        _depth += 1
    try:
        yield
    finally:
        with _lock:
            _depth -= 1
            if _depth == 0 and _limiter is not None:
                _limiter.restore_original_limits()
                _limiter = None


def with_one_blas_thread(func):
    """Decorator form of :func:`one_blas_thread`."""
    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        with one_blas_thread():
            return func(*args, **kwargs)
    return wrapper
