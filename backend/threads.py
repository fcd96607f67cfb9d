"""The thread limiter of numeric work.

Parallel work here uses Python threads with one torch thread each: LAPACK and GEMM calls with
several OpenMP threads slow down badly when the cores are shared with other work.
"""

from __future__ import annotations

import contextlib

import torch


@contextlib.contextmanager
def torch_threads(n: int):
    """Run torch with ``n`` intra-op threads inside the block (restored after)."""
    old = torch.get_num_threads()
    try:
        torch.set_num_threads(max(1, int(n)))
        yield
    finally:
        torch.set_num_threads(old)


def single_thread_worker() -> None:
    """``ThreadPoolExecutor(initializer=...)`` of workers that run torch on one thread each.

    ``get_num_threads`` first: it runs torch's per-thread start-up, which would otherwise run at
    the thread's first torch call and reset the count set here.
    """
    torch.get_num_threads()
    torch.set_num_threads(1)
