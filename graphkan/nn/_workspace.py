"""Reused scratch buffers for KANLinear's feature-block tiles and packed weight on CPU.

torch has no caching allocator on the CPU: every large temporary is fresh memory that the
operating system maps and zeroes page by page on first touch, which costs a KAN layer
about as much as computing its basis. The block tiles and the packed weight are
temporaries of one forward or backward call, so each thread keeps one buffer per role and
reuses it. What is kept is bounded (one tile of at most ``TILE_ELEMENTS`` and the largest
packed weight seen) and :func:`release_workspace` frees it. Buffers are thread-local
(calls from several threads never share one) and are never used while ``torch.compile``
traces (the compiled graph allocates its own).
"""

from __future__ import annotations

import threading

import torch
from torch import Tensor

# Larger requests than this (elements) are not kept: allocate them per call.
MAX_KEPT_ELEMENTS = 1 << 24


class _Buffers(threading.local):
    def __init__(self) -> None:
        self.by_role: dict[tuple[str, torch.dtype], Tensor] = {}


_buffers = _Buffers()


def scratch(role: str, shape: tuple[int, ...], like: Tensor) -> Tensor:
    """A contiguous tensor of ``shape`` with ``like``'s dtype and device, uninitialised;
    the same memory on every call with this ``role`` in this thread (when kept)."""
    numel = 1
    for size in shape:
        numel *= size
    if like.device.type != "cpu" or numel > MAX_KEPT_ELEMENTS or torch.compiler.is_compiling():
        return like.new_empty(shape)
    key = (role, like.dtype)
    buffer = _buffers.by_role.get(key)
    if buffer is None or buffer.numel() < numel:
        buffer = like.new_empty(numel)
        _buffers.by_role[key] = buffer
    return buffer[:numel].view(shape)


def release_workspace() -> None:
    """Free the scratch buffers that :class:`~graphkan.nn.KANLinear` keeps between calls
    in the calling thread (at most a few MiB; they are allocated again when needed)."""
    _buffers.by_role.clear()


def kept_bytes() -> int:
    """Bytes held by the calling thread's scratch buffers."""
    return sum(b.numel() * b.element_size() for b in _buffers.by_role.values())
