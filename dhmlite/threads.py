"""torch's intra-op thread pool for one block of work."""

from __future__ import annotations

import contextlib

import torch


@contextlib.contextmanager
def torch_threads(n: int):
    """Run a block with ``n`` torch intra-op threads (restored after). Small tensors are
    cheaper on one thread: each op handed to a second, passive OpenMP worker costs more than
    it takes, and on a shared machine spinning workers mostly steal the cores (a 30x
    slowdown was seen)."""
    old = torch.get_num_threads()
    if n == old:
        yield
        return
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)


def thread_map(fn, items, threads: int) -> list:
    """``[fn(x) for x in items]``, in order, run on ``threads`` Python threads with torch on
    one intra-op thread meanwhile (independent jobs whose NumPy, SciPy and torch calls
    release the GIL: the cores go to the jobs, not to OpenMP workers). ``threads <= 1`` or
    a single item: the plain loop."""
    items = list(items)
    if threads <= 1 or len(items) <= 1:
        return [fn(x) for x in items]
    from concurrent.futures import ThreadPoolExecutor

    with torch_threads(1), ThreadPoolExecutor(threads) as pool:
        return list(pool.map(fn, items))
