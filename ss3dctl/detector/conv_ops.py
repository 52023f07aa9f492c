"""Two convolution kernels for the pillar backbone's training on CPU, each the same arithmetic as
the dense convolution it replaces up to the order of the floating-point sums (``PillarConfig.kernels``).

``gemm-wgrad`` (:class:`WgradConv2d`): the weight gradient of a convolution as ``k * k`` matrix
products. oneDNN's fp32 backward-by-weights kernels on AVX2 CPUs reach a fraction of what its
forward and backward-by-data kernels do, and the weight gradient is a third of a training step's
FLOPs. For tap ``(i, j)`` of a stride-``s`` convolution, ``dW[:, :, i, j] = dY^T X_ij`` where
``X_ij`` holds the input pixel each output pixel reads through that tap. With the upstream gradient
zero-padded to the padded input's pixel grid (of each stride phase), every ``X_ij`` is one contiguous
block of the padded input's rows shifted by ``(i // s) * width + j // s``: a plain GEMM, no im2col
copy; each tap's product runs as one batched GEMM over chunks of the rows (a few parallel regions
per convolution: on a busy machine each region of two threads waits for both). The forward pass
and the gradient by the input stay oneDNN's.

``sparse-first-conv`` (:func:`sparse_conv`): the first backbone convolution computed from the
occupied pillars only, instead of over the BEV canvas they are scattered into (a few percent of
its cells hold a point). Output pixel ``o`` of tap ``(i, j)`` receives ``W_ij x_p`` from each
pillar ``p`` that the tap reads there, so the forward is one small GEMM per tap over the pillars
that tap reaches, added into the output rows; the backward gathers the output gradient at the same
rows (weight gradient: one GEMM per tap; pillar gradient: added back per tap). The canvas is never
made, nor its gradient.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["KERNELS", "WgradConv2d", "conv_weight_grad", "sparse_conv", "check_kernels"]

KERNELS = ("gemm-wgrad", "sparse-first-conv")
_CHUNK = 8192  # rows of one product in the weight gradient's batches (about)


def check_kernels(kernels) -> tuple[str, ...]:
    from ss3dctl.errors import ConfigError

    kernels = tuple(dict.fromkeys(str(k) for k in (kernels or ())))
    bad = [k for k in kernels if k not in KERNELS]
    if bad:
        raise ConfigError(f"pillars: unknown kernel '{bad[0]}' (choose from {', '.join(KERNELS)})")
    return kernels


# ---------------------------------------------------------------- the weight gradient as GEMMs


def conv_weight_grad(grad: torch.Tensor, x: torch.Tensor, kernel: int, stride: int, padding: int) -> torch.Tensor:
    """``dL/dW`` of ``conv2d(x, W, stride, padding)`` (square kernel, no dilation, one group) for the
    output gradient ``grad``; ``(C_out, C_in, k, k)`` with channels-last strides."""
    n, c, _, _ = x.shape
    co, ho, wo = grad.shape[1], grad.shape[2], grad.shape[3]
    k, s, p = kernel, stride, padding
    d = (k - 1) // s  # the largest shift, in phase pixels
    # Each phase's grid: every tap of every output pixel inside, and a spare zero row at the bottom
    # so the chunked rows below may run a little past the last output pixel.
    hq, wq = ho + d + 1, wo + d
    xh = x.permute(0, 2, 3, 1)
    # The padded input, big enough for s phases of (hq, wq) pixels (cropped or zero-padded at the end).
    xp = F.pad(xh, (0, 0, p, s * wq - xh.shape[2] - p, p, s * hq - xh.shape[1] - p))
    phases = {(0, 0): xp} if s == 1 else {(a, b): xp[:, a::s, b::s].contiguous() for a in range(s) for b in range(s)}
    flat = {key: v.reshape(-1, c) for key, v in phases.items()}
    gp = grad.new_zeros(n, hq, wq, co)
    gp[:, :ho, :wo] = grad.permute(0, 2, 3, 1)
    gflat = gp.view(-1, co)
    # Rows of gp up to its last output pixel, in nch equal chunks; a chunk's shifted input rows stay
    # inside the phase (the spare row gives wq rows of room, one per chunk is enough).
    need = (n - 1) * hq * wq + (ho - 1) * wq + wo
    nch = max(1, min(-(-need // _CHUNK), wq + 1))
    size = -(-need // nch)
    # Each tap's product as one batched GEMM over the chunks, summed after: the batch splits its
    # threads over the chunks. One GEMM per tap (a 64 x 64 result, a reduction over 10^5 rows) was
    # slower on two threads than on one.
    gb = gflat[:nch * size].view(nch, size, co).transpose(1, 2)
    out = grad.new_empty(k, k, co, c)
    for i in range(k):
        for j in range(k):
            off = (i // s) * wq + j // s
            xs = flat[(i % s, j % s)][off:off + nch * size].view(nch, size, c)
            torch.sum(torch.bmm(gb, xs), 0, out=out[i, j])
    return out.permute(2, 3, 0, 1).contiguous(memory_format=torch.channels_last)


class _WgradConv(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, weight, bias, stride, padding):
        ctx.save_for_backward(x, weight)
        ctx.conf = (stride, padding, bias is not None)
        return F.conv2d(x, weight, bias, stride, padding)

    @staticmethod
    def backward(ctx, grad):
        x, weight = ctx.saved_tensors
        stride, padding, has_bias = ctx.conf
        grad_x = grad_w = grad_b = None
        if ctx.needs_input_grad[0]:
            grad_x = torch.ops.aten.convolution_backward(grad, x, weight, None, [stride] * 2, [padding] * 2, [1, 1], False, [0, 0], 1,
                                                         [True, False, False])[0]
        if ctx.needs_input_grad[1]:
            grad_w = conv_weight_grad(grad, x, weight.shape[-1], stride, padding)
        if has_bias and ctx.needs_input_grad[2]:
            grad_b = grad.sum(dim=(0, 2, 3))
        return grad_x, grad_w, grad_b, None, None


class WgradConv2d(nn.Conv2d):
    """An ``nn.Conv2d`` (same parameters and state dict) whose weight gradient is computed by
    :func:`conv_weight_grad` in fp32 (or fp64) on CPU; anything else (autocast, another dtype or
    device, no gradient, a non-square kernel, dilation, groups) runs the ordinary convolution."""

    def forward(self, x):
        k, s, p = self.kernel_size, self.stride, self.padding
        plain = (x.device.type != "cpu" or x.dtype not in (torch.float32, torch.float64) or torch.is_autocast_enabled("cpu") or not torch.is_grad_enabled()
                 or k[0] != k[1] or s[0] != s[1] or p[0] != p[1] or p[0] > k[0] // 2 or self.dilation != (1, 1)
                 or self.groups != 1 or self.padding_mode != "zeros")
        if plain:
            return super().forward(x)
        return _WgradConv.apply(x, self.weight, self.bias, s[0], p[0])


# ---------------------------------------------------------------- the first convolution on the pillars


def _taps(pillar_rows: torch.Tensor, batch_size: int, grid: tuple[int, int], kernel: int, stride: int, padding: int):
    """Per tap ``(i, j)``: the pillars it reads and the output rows it writes. -> ``(out grid, taps)``."""
    ny, nx = grid
    ho, wo = (ny + 2 * padding - kernel) // stride + 1, (nx + 2 * padding - kernel) // stride + 1
    cell = pillar_rows % (ny * nx)
    b, iy, ix = pillar_rows // (ny * nx), cell // nx, cell % nx
    taps = []
    for i in range(kernel):
        ty = iy + padding - i
        oky = (ty >= 0) & (ty % stride == 0) & (ty // stride < ho)
        for j in range(kernel):
            tx = ix + padding - j
            ok = oky & (tx >= 0) & (tx % stride == 0) & (tx // stride < wo)
            sel = ok.nonzero().squeeze(1)
            if len(sel):
                taps.append((i, j, sel, (b[sel] * ho + ty[sel] // stride) * wo + tx[sel] // stride))
    return (ho, wo), taps


def _accumulator(dtype: torch.dtype) -> torch.dtype:
    return torch.float32 if dtype in (torch.bfloat16, torch.float16) else dtype


class _SparseConv(torch.autograd.Function):
    @staticmethod
    def forward(ctx, pillars, weight, pillar_rows, batch_size, grid, stride, padding):
        co, k = weight.shape[0], weight.shape[-1]
        (ho, wo), taps = _taps(pillar_rows, batch_size, grid, k, stride, padding)
        acc = _accumulator(pillars.dtype)  # taps add up in fp32 under bf16, as a convolution's sums do
        out = pillars.new_zeros(batch_size * ho * wo, co, dtype=acc)
        # scatter_add_, not index_add_: torch's CPU index_add_ of rows is many times slower with two threads.
        for i, j, sel, rows in taps:
            out.scatter_add_(0, rows[:, None].expand(-1, co), (pillars.index_select(0, sel) @ weight[:, :, i, j].t()).to(acc))
        ctx.save_for_backward(pillars, weight)
        ctx.taps = taps
        return out.to(pillars.dtype).view(batch_size, ho, wo, co).permute(0, 3, 1, 2)  # NCHW shape, channels-last memory

    @staticmethod
    def backward(ctx, grad):
        pillars, weight = ctx.saved_tensors
        g = grad.permute(0, 2, 3, 1).reshape(-1, grad.shape[1])
        grad_p = torch.zeros_like(pillars, dtype=_accumulator(pillars.dtype)) if ctx.needs_input_grad[0] else None
        grad_w = torch.zeros(weight.shape[0], weight.shape[2], weight.shape[3], weight.shape[1], dtype=weight.dtype, device=weight.device) \
            if ctx.needs_input_grad[1] else None
        for i, j, sel, rows in ctx.taps:
            gt = g.index_select(0, rows)
            if grad_w is not None:
                grad_w[:, i, j] = gt.t() @ pillars.index_select(0, sel)
            if grad_p is not None:
                grad_p.scatter_add_(0, sel[:, None].expand(-1, grad_p.shape[1]), (gt @ weight[:, :, i, j]).to(grad_p.dtype))
        if grad_p is not None:
            grad_p = grad_p.to(pillars.dtype)
        return grad_p, (grad_w.permute(0, 3, 1, 2) if grad_w is not None else None), None, None, None, None, None


def sparse_conv(pillars: torch.Tensor, pillar_rows: torch.Tensor, batch_size: int, grid: tuple[int, int], conv: nn.Conv2d) -> torch.Tensor:
    """``conv`` (square kernel, padding k // 2, no bias) of the ``(batch, C, ny, nx)`` canvas whose
    cell ``pillar_rows[p]`` (``b * ny * nx + iy * nx + ix``) holds ``pillars[p]`` and which is zero
    elsewhere, computed from the pillars alone. Under autocast the product runs in its dtype."""
    dev = pillars.device.type
    weight = conv.weight
    if torch.is_autocast_enabled(dev):
        dtype = torch.get_autocast_dtype(dev)
        with torch.autocast(dev, enabled=False):
            return _SparseConv.apply(pillars.to(dtype), weight.to(dtype), pillar_rows, batch_size, grid, conv.stride[0], conv.padding[0])
    return _SparseConv.apply(pillars, weight.to(pillars.dtype), pillar_rows, batch_size, grid, conv.stride[0], conv.padding[0])
