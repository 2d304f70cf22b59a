"""Batched tensors whose groups start where a tensor of their own would: on a 64-byte boundary.

A lockstep batch of episodes (`tnctl.control.lockstep`) computes each episode's products as one batched product,
and must give each episode the bits its run alone gives. MKL's small products round differently when an operand
starts off a 16-byte boundary (seen on the cart double pendulum: every other episode of a batch differed in the last
bits), and a tensor of its own always starts on a 64-byte one. In a `(G, ...)` tensor group g starts g x its size
further on, so a group size that is no multiple of 8 float64s puts some groups off the boundary: `aligned_groups`
copies such a tensor into one whose groups are padded to the boundary.
"""

from __future__ import annotations

import torch

#: Elements per 64 bytes of float64.
_ALIGN = 8


def aligned_groups(t: torch.Tensor) -> torch.Tensor:
    """`t` `(G, ...)` itself if its groups are dense, one after the other and each a multiple of 64 bytes long, else a
    copy whose group g starts on a 64-byte boundary. A group keeps its layout (a LAPACK result's column-major one
    too: a product reads its operands' strides), the groups padded apart."""
    size = t[0].numel() if t.shape[0] else 0
    inner = _dense_strides(t.shape[1:], t.stride()[1:])
    if inner is not None and t.stride(0) % _ALIGN == 0 and t.stride(0) >= size and t.data_ptr() % 64 == 0:
        return t
    return copy_groups(t, inner)


def copy_groups(t: torch.Tensor, inner: tuple[int, ...] | None = None) -> torch.Tensor:
    """A copy of `t` `(G, ...)` whose groups start on 64-byte boundaries, each laid out by `inner` (its strides;
    None: `t`'s own where they are dense, else contiguous)."""
    if inner is None:
        inner = _dense_strides(t.shape[1:], t.stride()[1:]) or torch.empty(t.shape[1:], dtype=t.dtype).stride()
    size = t[0].numel() if t.shape[0] else 0
    stride = -(-size // _ALIGN) * _ALIGN
    out = t.new_empty(t.shape[0] * stride).as_strided(t.shape, (stride, *inner))
    out.copy_(t)
    return out


def _dense_strides(shape: tuple[int, ...], strides: tuple[int, ...]) -> tuple[int, ...] | None:
    """`strides` if they lay `shape` out densely (some order of its dimensions, no gaps), else None."""
    expected = 1
    for size, stride in sorted(zip(shape, strides, strict=True), key=lambda d: d[1]):
        if size != 1 and stride != expected:
            return None
        expected *= size
    return tuple(strides)


def empty_groups(shape: tuple[int, ...], like: torch.Tensor) -> torch.Tensor:
    """An uninitialised `(G, ...)` tensor of `like`'s dtype, each group contiguous and on a 64-byte boundary."""
    size = 1
    for d in shape[1:]:
        size *= d
    stride = -(-size // _ALIGN) * _ALIGN
    inner = torch.empty(shape[1:], dtype=like.dtype).stride()
    return like.new_empty(shape[0] * stride).as_strided(shape, (stride, *inner))


def bmm(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """`a @ b` for `(G, r, k), (G, k, c)` (either may be a 2-D matrix shared by every group), written into groups on
    64-byte boundaries: MKL's product rounds by where it writes too. Each group equals its own `a[g] @ b[g]`."""
    g = a.shape[0] if a.dim() == 3 else b.shape[0]
    a = a.expand(g, -1, -1) if a.dim() == 2 else a
    b = b.expand(g, -1, -1) if b.dim() == 2 else b
    return torch.bmm(a, b, out=empty_groups((g, a.shape[1], b.shape[2]), a))
