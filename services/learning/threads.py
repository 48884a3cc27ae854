"""Keep BLAS single-threaded during fits.

Our EM kernels are GEMMs of an (N, 36) matrix with (36, K): far too small to gain from threads, and on
the 2-core cell machines two BLAS threads per process oversubscribe (fits measured 2-3x slower). The
benchmark pins threads through environment variables before numpy loads; library entry points that can
be called from an already-running process (CLI, service) use :func:`single_blas_thread` instead, which
uses threadpoolctl when it is installed and does nothing otherwise.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator


@contextlib.contextmanager
def single_blas_thread() -> Iterator[None]:
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover - threadpoolctl comes with scikit-learn
        yield
        return
    with threadpool_limits(limits=1, user_api="blas"):
        yield
