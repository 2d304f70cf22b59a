"""Batched tensors whose groups start where a tensor of their own would: on a 64-byte boundary.

A lockstep batch of episodes (`tnctl.control.lockstep`) computes each episode's products as one batched product,
and must give each episode the bits its run alone gives. MKL's small products round differently when an operand
starts off a 16-byte boundary (seen on the cart double pendulum: every other episode of a batch differed in the last
bits), and a tensor of its own always starts on a 64-byte one. In a `(G, ...)` tensor group g starts g x its size
further on, so a group size that is no multiple of 8 float64s puts some groups off the boundary: `aligned_groups`
copies such a tensor into one whose groups are padded to the boundary.
"""

from __future__ import annotations

import math

import torch

#: Elements per 64 bytes of float64.
_ALIGN = 8
#: PyTorch's batched products of fewer multiply-adds than this per group use its own loop, not MKL's kernel (ATen's
#: CPU `bmm`): they round otherwise than the episode's own product, so such groups go one by one.
SMALL_PRODUCT = 400


def aligned_groups(t: torch.Tensor) -> torch.Tensor:
    """`t` `(G, ...)` itself if its groups are contiguous, one after the other and each a multiple of 64 bytes long
    (or if it has one group: a tensor of its own), else a copy whose group g starts on a 64-byte boundary. A group
    keeps its layout (a LAPACK result's column-major one too: a product reads its operands' strides), the groups
    padded apart."""
    if t.shape[0] <= 1 or (t.is_contiguous() and math.prod(t.shape[1:]) % _ALIGN == 0 and t.data_ptr() % 64 == 0):
        return t
    return copy_groups(t)


def copy_groups(t: torch.Tensor) -> torch.Tensor:
    """A copy of `t` `(G, ...)` whose groups start on 64-byte boundaries, each laid out as `t`'s own where they are
    dense (else row-major)."""
    if t.shape[0] == 1 and t.is_contiguous():
        return t.clone(memory_format=torch.contiguous_format)  # a fresh tensor starts on the boundary
    inner = _dense_strides(t.shape[1:], t.stride()[1:]) or _row_major(t.shape[1:])
    return _padded(t.shape, inner, t).copy_(t)


def _padded(shape: tuple[int, ...], inner: tuple[int, ...], like: torch.Tensor) -> torch.Tensor:
    """An uninitialised `(G, ...)` tensor of `like`'s dtype, groups laid out by `inner`, each on a 64-byte boundary."""
    stride = -(-math.prod(shape[1:]) // _ALIGN) * _ALIGN
    return like.new_empty(shape[0] * stride).as_strided(shape, (stride, *inner))


def _row_major(shape: tuple[int, ...]) -> tuple[int, ...]:
    strides, step = [], 1
    for d in reversed(shape):
        strides.append(step)
        step *= d
    return tuple(reversed(strides))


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
    return _padded(shape, _row_major(tuple(shape[1:])), like)


def bmm(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """`a @ b` for `(G, r, k), (G, k, c)` (either may be a 2-D matrix shared by every group), written into groups on
    64-byte boundaries: MKL's product rounds by where it writes too. Each group equals its own `a[g] @ b[g]`."""
    g = a.shape[0] if a.dim() == 3 else b.shape[0]
    if g == 1 or a.shape[-2] * a.shape[-1] * b.shape[-1] < SMALL_PRODUCT:  # each its own product (`SMALL_PRODUCT`)
        return torch.stack([(a[i] if a.dim() == 3 else a) @ (b[i] if b.dim() == 3 else b) for i in range(g)])
    a = a.expand(g, -1, -1) if a.dim() == 2 else a
    b = b.expand(g, -1, -1) if b.dim() == 2 else b
    return torch.bmm(a, b, out=empty_groups((g, a.shape[1], b.shape[2]), a))


def baddbmm(bias: torch.Tensor, h: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """`bias + h @ w` for `(G, R, k)` rows and weights `(G, k, c)` (bias broadcast to `(G, R, c)`): each group as its
    own `torch.addmm(bias[g], h[g], w[g])` gives it, to the bit (a small product group by group, `SMALL_PRODUCT`;
    the caller keeps `h`'s groups on their boundaries, `aligned_groups`)."""
    g, r, k = h.shape
    if r * k * w.shape[-1] >= SMALL_PRODUCT:
        return torch.baddbmm(bias, h, w)
    b = bias.expand(g, *bias.shape[-2:]) if bias.dim() == 3 else bias.expand(g, 1, bias.shape[-1])
    return torch.stack([torch.addmm(b[i, 0] if b.shape[1] == 1 else b[i], h[i], w[i]) for i in range(g)])
