"""The pillar encoder's hot parts: per-point features of a batch, and pillar max-pooling.

``pillar_features`` (numba, data side) bins a batch's points into pillars and computes each point's
9 features in one pass over the points, with the arithmetic (and float32/float64 types) of the numpy
version it replaced, which sorted the pillar ids (``np.unique``) and made a dozen passes.

Pillar max-pooling: per-point features -> one feature row per occupied pillar -> the BEV canvas.

``pillar_max(src, point_pillar, pillar_rows, rows)`` returns a ``(rows, C)`` canvas whose row
``pillar_rows[p]`` is the channel-wise maximum of the ``src`` rows of the points in pillar ``p``
(``point_pillar`` gives each point's pillar, ``len(pillar_rows)`` marks padding points) and zero
elsewhere. ``src >= 0`` (it follows a ReLU), so the maximum starts from 0. The gradient of a
pillar's channel goes to every point that equals its maximum (ties, common in bf16, all get it).
``pillar_pool(src, point_pillar, n_pillars)`` returns the ``(n_pillars, C)`` maxima themselves,
without the canvas (what the sparse first convolution of ``conv_ops`` reads).

On CPU both directions are single-pass numba kernels over the tensors' bit patterns: non-negative
floats (bf16 as int16, fp32 as int32) order like their bits, and equal values have equal bits
(the one exception, -0.0, has a zero gradient behind its ReLU anyway). ``scatter_reduce`` with a
backward of gathers, a comparison and a masked product makes several passes over the
(points x channels) tensor and was a quarter of a training step. Elsewhere (CUDA) the same
arithmetic runs as torch ops.
"""

from __future__ import annotations

import numba
import numpy as np
import torch

__all__ = ["pillar_features", "pillar_max", "pillar_pool"]

_BITS = {torch.bfloat16: torch.int16, torch.float16: torch.int16, torch.float32: torch.int32}


@numba.njit(cache=True, nogil=True)
def _max_forward(bits, point_pillar, out):  # pragma: no cover - numba
    n_pillars = out.shape[0]
    for i in range(bits.shape[0]):
        p = point_pillar[i]
        if p >= n_pillars:
            continue
        for k in range(bits.shape[1]):
            if bits[i, k] > out[p, k]:
                out[p, k] = bits[i, k]


@numba.njit(cache=True, nogil=True)
def _max_backward(bits, point_pillar, pillar_bits, grad_bits, out):  # pragma: no cover - numba
    n_pillars = pillar_bits.shape[0]
    for i in range(bits.shape[0]):
        p = point_pillar[i]
        for k in range(bits.shape[1]):
            if p < n_pillars and bits[i, k] == pillar_bits[p, k]:
                out[i, k] = grad_bits[p, k]
            else:
                out[i, k] = 0


@numba.njit(cache=True, nogil=True)
def _features(pts, batch_of, n_clouds, lo, half, ps, nx, ny):  # pragma: no cover - numba
    """-> (feats (n, 9) float32, point_pillar (n,), pillar_rows (P,)); pillars numbered by canvas row."""
    n = pts.shape[0]
    per = nx * ny
    ps32 = np.float32(ps)
    lo32 = (np.float32(lo[0]), np.float32(lo[1]))
    centre32 = (np.float32(lo[0] + half[0]), np.float32(lo[1] + half[1]), np.float32(lo[2] + half[2]))
    half32 = (np.float32(half[0]), np.float32(half[1]), np.float32(half[2]))
    row = np.empty(n, np.int64)
    pillar_of_row = np.full(n_clouds * per, -1, np.int64)
    for i in range(n):
        ix = min(max(np.int64((pts[i, 0] - lo32[0]) / ps32), 0), nx - 1)
        iy = min(max(np.int64((pts[i, 1] - lo32[1]) / ps32), 0), ny - 1)
        row[i] = batch_of[i] * per + iy * nx + ix
        pillar_of_row[row[i]] = 0
    n_pillars = 0
    for r in range(len(pillar_of_row)):  # pillar ids in canvas-row order, as np.unique sorts them
        if pillar_of_row[r] == 0:
            pillar_of_row[r] = n_pillars
            n_pillars += 1
    pillar_rows = np.empty(n_pillars, np.int64)
    for r in range(len(pillar_of_row)):
        if pillar_of_row[r] >= 0:
            pillar_rows[pillar_of_row[r]] = r
    sums = np.zeros((n_pillars, 3))
    counts = np.zeros(n_pillars, np.int64)
    point_pillar = np.empty(n, np.int64)
    for i in range(n):
        p = pillar_of_row[row[i]]
        point_pillar[i] = p
        counts[p] += 1
        for k in range(3):
            sums[p, k] += np.float64(pts[i, k])
    feats = np.empty((n, 9), np.float32)
    for i in range(n):
        p = point_pillar[i]
        for k in range(3):
            feats[i, k] = (pts[i, k] - centre32[k]) / half32[k]
            feats[i, 4 + k] = np.float32((np.float64(pts[i, k]) - sums[p, k] / max(counts[p], 1)) / ps)
        feats[i, 3] = pts[i, 3]
        cell = row[i] % per
        cx = lo[0] + ((cell % nx) + 0.5) * ps
        cy = lo[1] + ((cell // nx) + 0.5) * ps
        feats[i, 7] = np.float32((np.float64(pts[i, 0]) - cx) / ps)
        feats[i, 8] = np.float32((np.float64(pts[i, 1]) - cy) / ps)
    return feats, point_pillar, pillar_rows


def pillar_features(clouds, lo, hi, pillar_size: float, grid: tuple[int, int]):
    """Per-point features of cropped ``clouds`` (each ``(n_b, >=4)`` float32, inside ``[lo, hi)``):
    ``[x, y, z (scaled to [-1, 1]), intensity, offsets to the pillar mean (3), offsets to the
    pillar centre (2)]`` (offsets in pillar sizes), each point's pillar and each pillar's canvas row
    ``b * ny * nx + iy * nx + ix``. -> ``(feats (n, 9), point_pillar (n,), pillar_rows (P,))``."""
    ny, nx = grid
    pts = np.ascontiguousarray(np.concatenate([np.asarray(c, np.float32)[:, :4] for c in clouds]) if clouds else np.zeros((0, 4), np.float32))
    batch_of = np.concatenate([np.full(len(c), b, np.int64) for b, c in enumerate(clouds)]) if clouds else np.zeros(0, np.int64)
    lo = np.asarray(lo[:3], np.float64)
    half = 0.5 * (np.asarray(hi[:3], np.float64) - lo)
    return _features(pts, batch_of, len(clouds), lo, half, float(pillar_size), int(nx), int(ny))


def _pool_cpu(src, point_pillar, n_pillars):
    """-> (src contiguous, (n_pillars, C) maxima): the numba forward kernel."""
    src = src.contiguous()
    bits = _BITS[src.dtype]
    pillars = src.new_zeros(n_pillars, src.shape[1])
    _max_forward(src.view(bits).numpy(), point_pillar.numpy(), pillars.view(bits).numpy())
    return src, pillars


def _unpool_cpu(src, point_pillar, pillars, grad_pillars):
    """The gradient by the points of the maxima's gradient ``grad_pillars``: the numba backward kernel."""
    bits = _BITS[src.dtype]
    grad_pillars = grad_pillars.to(src.dtype).contiguous()
    out = torch.empty_like(src)
    _max_backward(src.view(bits).numpy(), point_pillar.numpy(), pillars.view(bits).numpy(), grad_pillars.view(bits).numpy(), out.view(bits).numpy())
    return out


class _PillarMaxCPU(torch.autograd.Function):
    @staticmethod
    def forward(ctx, src, point_pillar, pillar_rows, rows):
        src, pillars = _pool_cpu(src, point_pillar, len(pillar_rows))
        canvas = src.new_zeros(rows, src.shape[1])
        canvas.index_copy_(0, pillar_rows, pillars)
        ctx.save_for_backward(src, point_pillar, pillar_rows, pillars)
        return canvas

    @staticmethod
    def backward(ctx, grad):
        src, point_pillar, pillar_rows, pillars = ctx.saved_tensors
        return _unpool_cpu(src, point_pillar, pillars, grad.index_select(0, pillar_rows)), None, None, None


class _PillarPoolCPU(torch.autograd.Function):
    @staticmethod
    def forward(ctx, src, point_pillar, n_pillars):
        src, pillars = _pool_cpu(src, point_pillar, n_pillars)
        ctx.save_for_backward(src, point_pillar, pillars)
        return pillars

    @staticmethod
    def backward(ctx, grad):
        src, point_pillar, pillars = ctx.saved_tensors
        return _unpool_cpu(src, point_pillar, pillars, grad), None, None


class _PillarMaxTorch(torch.autograd.Function):
    @staticmethod
    def forward(ctx, src, point_pillar, pillar_rows, rows):
        n_pillars, channels = len(pillar_rows), src.shape[1]
        pillars = src.new_zeros(n_pillars + 1, channels)  # the last row takes the padding points
        pillars.scatter_reduce_(0, point_pillar[:, None].expand(-1, channels), src, "amax", include_self=True)
        pillars = pillars[:n_pillars]
        canvas = src.new_zeros(rows, channels)
        canvas.index_copy_(0, pillar_rows, pillars)
        ctx.save_for_backward(src, point_pillar, pillar_rows, pillars)
        return canvas

    @staticmethod
    def backward(ctx, grad):
        src, point_pillar, pillar_rows, pillars = ctx.saved_tensors
        grad_pillars = grad.index_select(0, pillar_rows)
        pad = grad_pillars.new_zeros(1, grad_pillars.shape[1])
        grad_points = torch.cat([grad_pillars, pad]).index_select(0, point_pillar)
        is_max = src == torch.cat([pillars, pad]).index_select(0, point_pillar)
        return grad_points.masked_fill_(~is_max, 0), None, None, None  # padding rows: 0 (pad is zero)


def pillar_pool(src: torch.Tensor, point_pillar: torch.Tensor, n_pillars: int) -> torch.Tensor:
    """The ``(n_pillars, C)`` pillar maxima themselves (the rows ``pillar_max`` scatters into its canvas)."""
    if src.device.type == "cpu" and src.dtype in _BITS:
        return _PillarPoolCPU.apply(src, point_pillar, n_pillars)
    rows = torch.arange(n_pillars, device=src.device)
    return _PillarMaxTorch.apply(src, point_pillar, rows, n_pillars)


def pillar_max(src: torch.Tensor, point_pillar: torch.Tensor, pillar_rows: torch.Tensor, rows: int) -> torch.Tensor:
    """The ``(rows, C)`` canvas of pillar maxima (see the module docstring)."""
    if src.device.type == "cpu" and src.dtype in _BITS:
        return _PillarMaxCPU.apply(src, point_pillar, pillar_rows, rows)
    return _PillarMaxTorch.apply(src, point_pillar, pillar_rows, rows)
