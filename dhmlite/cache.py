"""A small cache of what is derived from a tensor's content (a mesh's edge table, its
Laplacian), keyed on that content: a hash of its bytes, never its address. A freed faces
tensor's ``data_ptr()`` is soon reused by the next tensor of its size, and a key on the
address would then hand another mesh's topology back.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from typing import Any

import torch


def content_key(x: torch.Tensor) -> tuple:
    """``(dtype, shape, digest)``: names ``x`` by what it holds (BLAKE2b of its bytes, copied
    to the CPU first where it lives elsewhere)."""
    a = x.detach().cpu().contiguous()
    return str(a.dtype), tuple(a.shape), hashlib.blake2b(a.numpy(), digest_size=16).digest()


class ContentCache:
    """Up to ``size`` values, each built once per content of a key tensor (and any other
    hashable keys); cleared when full."""

    def __init__(self, size: int = 8):
        self.size = size
        self._items: dict = {}

    def get(self, x: torch.Tensor, extra: tuple, build: Callable[[], Any]) -> Any:
        """The value for ``x``'s content and ``extra``, made by ``build()`` on a miss."""
        key = (content_key(x), *extra)
        hit = self._items.get(key)
        if hit is None:
            if len(self._items) >= self.size:
                self._items.clear()
            hit = self._items[key] = build()
        return hit
