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
