"""A CPU pillar / BEV detector in pure PyTorch (PointPillars encoder + CenterPoint head).

Pipeline for a batch of point clouds:

1. ``make_batch`` (numpy, data-loader side): crop to the range, cap the point count, compute each
   point's pillar (BEV cell) and the pillar means (one numba pass, ``pillar_ops``); per-point features are
   ``[x, y, z, intensity, offsets to the pillar mean (3), offsets to the pillar centre (2)]``
   (scaled to O(1)); the per-point tensors are padded to a multiple of ``point_bucket`` so their
   shapes repeat (oneDNN caches kernels per shape). Targets are drawn here too (``center_targets``):
   one Gaussian heatmap per class (CenterPoint radius rule) and, at each object's centre cell,
   regression targets ``[dx, dy offset in the cell, z, log l, log w, log h, sin 2h, cos 2h]`` plus a
   2-bin heading direction class (SECOND's, bins split at pi/4 and 5pi/4): the doubled angle is free
   of the front/back ambiguity an L1 on (sin h, cos h) averages away.
2. The model: a per-point MLP, max-pooled per pillar into the fixed-size BEV canvas
   (``pillar_ops.pillar_max``: numba kernels on CPU), a 2D CNN (strided blocks, upsample + concat to the head stride),
   a heatmap head (focal loss on Gaussian targets) and a regression head (L1 at the centres).
3. ``detect``: sigmoid heatmap, 3x3 max-pool peak extraction, top-K, score threshold, per-class
   rotated NMS. With ``nms=False`` neither the peak suppression nor NMS nor the top-K is applied
   (every cell above the threshold is a detection: the near-duplicates background mining wants;
   ``max_dets=None`` keeps all of them).

bf16 autocast + channels_last are used where the CPU has bf16 support (``precision="auto"``), fp32
elsewhere. Setting ``detector.device = "cuda"`` moves the weights; the batches follow in ``forward``
and ``detect``, and ``auto`` then means bf16 autocast where the GPU has it.
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ss3dctl.detector.base import BaseDetector, Detections, Sample, register_detector
from ss3dctl.detector.center_targets import DIR_OFFSET, N_DIR, N_REG, encode_targets
from ss3dctl.detector.conv_ops import WgradConv2d, check_kernels, sparse_conv
from ss3dctl.detector.pillar_ops import pillar_features, pillar_max, pillar_pool
from ss3dctl.errors import ConfigError, InputError
from ss3dctl.tables.common import CLASSES

__all__ = ["PillarConfig", "PillarDetector", "SIZES", "bf16_supported", "resolve_precision"]

# Per size: point-MLP widths; backbone blocks (number of 3x3 convs, channels, stride vs previous);
# channels of each upsampled branch; head channels.
SIZES: dict[str, dict] = {
    "micro": {"pfn": (16,), "blocks": ((1, 16, 2), (1, 32, 2)), "up": 16, "head": 16},
    "tiny": {"pfn": (32,), "blocks": ((2, 32, 2), (2, 64, 2)), "up": 32, "head": 32},
    "small": {"pfn": (32, 64), "blocks": ((4, 64, 2), (4, 128, 2)), "up": 64, "head": 64},
}

def bf16_supported() -> bool:
    """True when oneDNN is available and the CPU does bf16 natively (AVX512-BF16 or AMX)."""
    if not torch.backends.mkldnn.is_available():
        return False
    checks = [getattr(torch.cpu, n, None) for n in ("_is_avx512_bf16_supported", "_is_amx_tile_supported")]
    for check in checks:
        if check is None:
            continue
        try:
            if check():
                return True
        except Exception:  # pragma: no cover - private API
            continue
    return False


def resolve_precision(precision: str, device: str = "cpu") -> str:
    """``auto`` -> bf16 where the device does it natively (a CPU with AVX512-BF16/AMX, a CUDA GPU
    with bf16), else fp32."""
    if precision != "auto":
        return precision
    if device == "cuda":
        return "bf16" if torch.cuda.is_available() and torch.cuda.is_bf16_supported() else "fp32"
    return "bf16" if bf16_supported() else "fp32"


@dataclass(frozen=True)
class PillarConfig:
    """Pillar detector configuration (all architecture fields are checked when loading weights)."""

    size: str = "small"
    x_range: tuple[float, float] = (0.0, 70.4)
    y_range: tuple[float, float] = (-40.0, 40.0)
    z_range: tuple[float, float] = (-3.0, 1.0)
    pillar_size: float = 0.32
    head_stride: int = 2
    classes: tuple[str, ...] = CLASSES
    max_points: int = 200_000  # per scene, after cropping; more are subsampled (deterministically)
    hard_max_points: int = 2_000_000  # a scene with more raw points is refused
    point_bucket: int = 16384  # per-point tensors are padded to a multiple of this
    max_objects: int = 128  # regression targets per scene
    gaussian_overlap: float = 0.1
    min_radius: int = 2
    reg_weight: float = 0.25
    dir_weight: float = 0.2
    pre_max: int = 1000  # candidates taken from the heatmap before NMS
    precision: str = "auto"  # auto | bf16 | fp32 (runtime: not part of the weights' identity)
    # Alternative CPU kernels (conv_ops), the same arithmetic up to the order of the sums: "gemm-wgrad"
    # (convolutions' weight gradients as GEMMs, fp32), "sparse-first-conv" (the first convolution from
    # the occupied pillars, no canvas). Runtime, like precision.
    kernels: tuple[str, ...] = ()

    def __post_init__(self):
        if self.size not in SIZES:
            raise ConfigError(f"pillars: unknown size '{self.size}' (micro, tiny, small)")
        if self.precision not in ("auto", "bf16", "fp32"):
            raise ConfigError(f"pillars: precision must be auto, bf16 or fp32, not '{self.precision}'")
        for name in ("x_range", "y_range", "z_range"):
            lo, hi = getattr(self, name)
            if not hi > lo:
                raise ConfigError(f"pillars: {name} must be (low, high) with high > low, got {(lo, hi)}")
            object.__setattr__(self, name, (float(lo), float(hi)))
        object.__setattr__(self, "classes", tuple(self.classes))
        object.__setattr__(self, "kernels", check_kernels(self.kernels))
        if not self.pillar_size > 0:
            raise ConfigError("pillars: pillar_size must be > 0")
        if self.head_stride not in (1, 2, 4, 8):
            raise ConfigError(f"pillars: head_stride must be 1, 2, 4 or 8, got {self.head_stride}")
        if self.max_points < 1 or self.hard_max_points < self.max_points:
            raise ConfigError("pillars: need 1 <= max_points <= hard_max_points")

    @property
    def grid(self) -> tuple[int, int]:
        """Canvas size ``(ny, nx)`` in pillars."""
        nx = int(round((self.x_range[1] - self.x_range[0]) / self.pillar_size))
        ny = int(round((self.y_range[1] - self.y_range[0]) / self.pillar_size))
        return ny, nx

    @property
    def out_grid(self) -> tuple[int, int]:
        ny, nx = self.grid
        s = self.head_stride
        return -(-ny // s), -(-nx // s)


# ---------------------------------------------------------------- network


def _conv_bn(cin, cout, stride=1, k=3, conv=nn.Conv2d):
    return [conv(cin, cout, k, stride=stride, padding=k // 2, bias=False), nn.BatchNorm2d(cout, eps=1e-3, momentum=0.1), nn.ReLU(inplace=True)]


class PillarNet(nn.Module):
    def __init__(self, cfg: PillarConfig, n_features: int = 9):
        super().__init__()
        spec = SIZES[cfg.size]
        self.cfg = cfg
        self.sparse_first = "sparse-first-conv" in cfg.kernels
        conv = WgradConv2d if "gemm-wgrad" in cfg.kernels else nn.Conv2d
        layers = []
        cin = n_features
        for width in spec["pfn"]:
            layers += [nn.Linear(cin, width), nn.ReLU(inplace=True)]
            cin = width
        self.pfn = nn.Sequential(*layers)
        self.canvas_channels = cin
        blocks = []
        ups = []
        stride = 1
        for n_convs, width, s in spec["blocks"]:
            mods = _conv_bn(cin, width, stride=s, conv=conv)
            for _ in range(n_convs - 1):
                mods += _conv_bn(width, width, conv=conv)
            blocks.append(nn.Sequential(*mods))
            cin = width
            stride *= s
            head = cfg.head_stride
            if stride > head:
                f = stride // head
                up = [nn.ConvTranspose2d(width, spec["up"], f, stride=f, bias=False), nn.BatchNorm2d(spec["up"], eps=1e-3, momentum=0.1), nn.ReLU(inplace=True)]
            elif stride == head:
                up = _conv_bn(width, spec["up"], k=1, conv=conv)
            else:
                f = head // stride  # kernel f, stride f, no padding
                up = [nn.Conv2d(width, spec["up"], f, stride=f, bias=False), nn.BatchNorm2d(spec["up"], eps=1e-3, momentum=0.1), nn.ReLU(inplace=True)]
            ups.append(nn.Sequential(*up))
        self.blocks = nn.ModuleList(blocks)
        self.ups = nn.ModuleList(ups)
        hc = spec["head"]
        self.shared = nn.Sequential(*_conv_bn(spec["up"] * len(ups), hc, conv=conv))
        n_cls = len(cfg.classes)
        self.hm = nn.Sequential(*_conv_bn(hc, hc, conv=conv), conv(hc, n_cls, 1))
        self.reg = nn.Sequential(*_conv_bn(hc, hc, conv=conv), conv(hc, N_REG + N_DIR, 1))
        nn.init.constant_(self.hm[-1].bias, -2.19)  # prior 0.1 (CenterPoint)
        nn.init.zeros_(self.reg[-1].bias)
        nn.init.normal_(self.reg[-1].weight, std=0.001)

    def forward(self, feats: torch.Tensor, point_pillar: torch.Tensor, pillar_rows: torch.Tensor, batch_size: int):
        ny, nx = self.cfg.grid
        h = self.pfn(feats)
        if self.sparse_first:  # the first convolution straight from the pillars (same sums, no canvas)
            x = sparse_conv(pillar_pool(h, point_pillar, len(pillar_rows)), pillar_rows, batch_size, (ny, nx), self.blocks[0][0])
        else:
            canvas = pillar_max(h, point_pillar, pillar_rows, batch_size * ny * nx)
            x = canvas.view(batch_size, ny, nx, -1).permute(0, 3, 1, 2)  # channels_last NCHW
        oy, ox = self.cfg.out_grid
        outs = []
        for k, (block, up) in enumerate(zip(self.blocks, self.ups)):
            x = block[1:](x) if k == 0 and self.sparse_first else block(x)
            u = up(x)
            if u.shape[2:] != (oy, ox):
                # A transposed conv overshoots odd grids by a row/column. Crop with a negative pad: a
                # slice's backward writes its gradient into a fresh NCHW tensor (a slow, layout-
                # changing copy even when nothing is cut, as for most branches), a pad keeps NHWC.
                u = F.pad(u, (0, ox - u.shape[3], 0, oy - u.shape[2]))
            outs.append(u)
        y = self.shared(torch.cat(outs, dim=1))
        return self.hm(y), self.reg(y)


# ---------------------------------------------------------------- the detector


@dataclass
class PillarBatch:
    feats: torch.Tensor  # (Npad, 9) float32
    point_pillar: torch.Tensor  # (Npad,) int64 occupied pillar of each point (padding = len(pillar_rows))
    pillar_rows: torch.Tensor  # (P,) int64 canvas row (b * ny * nx + iy * nx + ix) of each occupied pillar
    batch_size: int
    n_points: int
    heatmap: torch.Tensor | None = None  # (B, C, h, w)
    neg_weight: torch.Tensor | None = None  # (B, 1, h, w) 0 on don't-care footprints
    ind: torch.Tensor | None = None  # (B, K) flat cell index
    mask: torch.Tensor | None = None  # (B, K) float
    reg: torch.Tensor | None = None  # (B, K, 8)
    dir: torch.Tensor | None = None  # (B, K) direction bin


@register_detector("pillars")
class PillarDetector(BaseDetector):
    """PointPillars-style encoder, CenterPoint-style head; see the module docstring."""

    config_class = PillarConfig
    runtime_fields = ("precision", "max_points", "hard_max_points", "point_bucket", "pre_max", "kernels")

    def __init__(self, config: PillarConfig = PillarConfig()):
        super().__init__(config)
        self.module = PillarNet(config)
        self.precision = resolve_precision(config.precision)
        if self.precision == "bf16" and not torch.backends.mkldnn.is_available():
            raise ConfigError("pillars: precision bf16 needs oneDNN (torch.backends.mkldnn)")
        self.channels_last = torch.backends.mkldnn.is_available()
        if self.channels_last:
            self.module = self.module.to(memory_format=torch.channels_last)
        self._device = "cpu"
        self._set_relu_inplace()

    def _set_relu_inplace(self) -> None:
        # On CPU an in-place ReLU on a bf16 tensor is slower than one that writes a new tensor (a
        # sizeable share of a training step); in fp32 in place wins.
        inplace = not (self.device == "cpu" and self.precision == "bf16")
        for m in self.module.modules():
            if isinstance(m, nn.ReLU):
                m.inplace = inplace

    @property
    def device(self) -> str:
        return self._device

    @device.setter
    def device(self, device: str) -> None:
        """Move the weights to ``device`` (cpu or cuda); ``precision="auto"`` is resolved again for it."""
        kind = torch.device(device).type
        self.module.to(device)
        if kind == "cuda" and not self.channels_last:
            self.module.to(memory_format=torch.channels_last)  # NHWC suits cuDNN's bf16 kernels too
            self.channels_last = True
        self._device = kind
        self.precision = resolve_precision(self.config.precision, kind)
        self._set_relu_inplace()

    # ------------------------------------------------------------ basics
    @property
    def point_range(self):
        c = self.config
        return (c.x_range[0], c.y_range[0], c.z_range[0], c.x_range[1], c.y_range[1], c.z_range[1])

    def autocast(self):
        if self.precision == "bf16":
            return torch.autocast(self.device, dtype=torch.bfloat16)
        return contextlib.nullcontext()

    def _net(self, feats, point_pillar, pillar_rows, batch_size: int):
        """The network on the detector's device: ``(heatmap logits, regression)`` in fp32."""
        dev = self.device
        with self.autocast():
            hm, reg = self.module(feats.to(dev, non_blocking=True), point_pillar.to(dev, non_blocking=True),
                                  pillar_rows.to(dev, non_blocking=True), batch_size)
        return hm.float(), reg.float()

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.module.parameters())

    # ------------------------------------------------------------ batching
    def _crop(self, points: np.ndarray, where: str) -> np.ndarray:
        c = self.config
        pts = np.asarray(points, dtype=np.float32)
        if pts.ndim != 2 or pts.shape[1] < 4:
            raise InputError(f"{where}: points must have shape (N, 4), got {pts.shape}")
        if len(pts) == 0:
            raise InputError(f"{where}: empty scene (no points)")
        if len(pts) > c.hard_max_points:
            raise InputError(f"{where}: {len(pts)} points, more than the limit of {c.hard_max_points}")
        x, y, z = pts[:, 0], pts[:, 1], pts[:, 2]
        keep = (
            (x >= c.x_range[0]) & (x < c.x_range[1]) & (y >= c.y_range[0]) & (y < c.y_range[1])
            & (z >= c.z_range[0]) & (z < c.z_range[1])
        )
        pts = pts[keep]
        if len(pts) > c.max_points:
            rng = np.random.default_rng(len(pts))
            pts = pts[np.sort(rng.choice(len(pts), c.max_points, replace=False))]
        return pts

    def _point_tensors(self, clouds: Sequence[np.ndarray]):
        c = self.config
        feats, point_pillar, pillar_rows = pillar_features(clouds, self.point_range[:3], self.point_range[3:], c.pillar_size, c.grid)
        n = len(feats)
        bucket = c.point_bucket
        npad = max(bucket, -(-n // bucket) * bucket)
        f = np.zeros((npad, 9), np.float32)
        f[:n] = feats
        padded = np.full(npad, len(pillar_rows), np.int64)  # padding points belong to no pillar
        padded[:n] = point_pillar
        return torch.from_numpy(f), torch.from_numpy(padded), torch.from_numpy(pillar_rows), n

    def make_batch(self, samples: Sequence[Sample]) -> PillarBatch:
        c = self.config
        clouds = [self._crop(s.points, s.scene_id or "sample") for s in samples]
        feats, point_pillar, pillar_rows, n = self._point_tensors(clouds)
        t = encode_targets([s.boxes for s in samples], [s.labels for s in samples], c)
        return PillarBatch(
            feats=feats,
            point_pillar=point_pillar,
            pillar_rows=pillar_rows,
            batch_size=len(samples),
            n_points=n,
            heatmap=torch.from_numpy(t.heatmap),
            neg_weight=torch.from_numpy(t.neg_weight),
            ind=torch.from_numpy(t.ind),
            mask=torch.from_numpy(t.mask),
            reg=torch.from_numpy(t.reg),
            dir=torch.from_numpy(t.dir),
        )

    # ------------------------------------------------------------ training
    def forward(self, batch: PillarBatch):
        return self._net(batch.feats, batch.point_pillar, batch.pillar_rows, batch.batch_size)

    def loss(self, batch: PillarBatch):
        hm, reg = self.forward(batch)
        dev = self.device
        gt, neg_weight, ind, mask, reg_target, dirs = (
            t.to(dev, non_blocking=True) for t in (batch.heatmap, batch.neg_weight, batch.ind, batch.mask, batch.reg, batch.dir))
        pred = torch.sigmoid(hm).clamp(1e-4, 1 - 1e-4)
        pos = gt.eq(1).float()
        neg = (1 - pos) * neg_weight
        pos_loss = (torch.log(pred) * (1 - pred).pow(2) * pos).sum()
        neg_loss = (torch.log(1 - pred) * pred.pow(2) * (1 - gt).pow(4) * neg).sum()
        num_pos = pos.sum().clamp(min=1.0)
        hm_loss = -(pos_loss + neg_loss) / num_pos
        b, ch, h, w = reg.shape
        flat = reg.permute(0, 2, 3, 1).reshape(b, h * w, ch)
        gathered = flat.gather(1, ind[:, :, None].expand(-1, -1, ch))
        m = mask[:, :, None]
        n_obj = mask.sum().clamp(min=1.0)
        box_pred = gathered[:, :, :N_REG]
        reg_loss = F.l1_loss(box_pred * m, reg_target * m, reduction="none").sum(dim=(0, 1)) / n_obj
        reg_total = reg_loss.sum()
        dir_logits = gathered[:, :, N_REG:].reshape(-1, N_DIR)
        dir_ce = F.cross_entropy(dir_logits, dirs.reshape(-1), reduction="none")
        dir_loss = (dir_ce * mask.reshape(-1)).sum() / n_obj
        loss = hm_loss + self.config.reg_weight * reg_total + self.config.dir_weight * dir_loss
        # One device->host copy for all the logged parts (each float() would be a sync on CUDA).
        values = torch.stack([hm_loss, reg_total, reg_loss[:3].sum(), reg_loss[3:6].sum(), reg_loss[6:8].sum(), dir_loss]).detach()
        parts = dict(zip(("hm", "reg", "loc", "dim", "rot", "dir"), values.tolist()))
        return loss, parts

    # ------------------------------------------------------------ inference
    @torch.no_grad()
    def detect(self, points, score_thresh: float = 0.1, nms: bool = True, nms_iou=0.1, max_dets: int = 100,
               scene_ids: Sequence[str] | None = None) -> list[Detections]:
        return self.detect_passes(points, [(score_thresh, nms, max_dets)], nms_iou, scene_ids)[0]

    def detect_passes(self, points, passes: Sequence[tuple[float, bool, int]], nms_iou=0.1,
                      scene_ids: Sequence[str] | None = None) -> list[list[Detections]]:
        """One forward pass, decoded once per ``(score_thresh, nms, max_dets)`` in ``passes``
        (predict's plain and no-NMS outputs differ only after the network)."""
        if len(points) == 0:
            return [[] for _ in passes]
        samples = [
            Sample(points=p, boxes=np.zeros((0, 7)), labels=np.zeros(0, np.int64), scene_id=(scene_ids[i] if scene_ids else f"scene {i}"))
            for i, p in enumerate(points)
        ]
        clouds = [self._crop(s.points, s.scene_id) for s in samples]
        feats, point_pillar, pillar_rows, _ = self._point_tensors(clouds)
        was_training = self.module.training
        self.module.eval()
        try:
            with torch.no_grad():
                hm, reg = self._net(feats, point_pillar, pillar_rows, len(clouds))
        finally:
            self.module.train(was_training)
        heat = torch.sigmoid(hm.float()).cpu()
        reg = reg.float().cpu()
        return [self._decode(heat, reg, thresh, use_nms, cap, nms_iou) for thresh, use_nms, cap in passes]

    def _decode(self, heat, reg, score_thresh: float, nms: bool, max_dets: int, nms_iou) -> list[Detections]:
        from ss3dctl.geometry import rotated_nms

        c = self.config
        n_cls = len(c.classes)
        if nms:
            peak = F.max_pool2d(heat, 3, stride=1, padding=1)
            cand = heat * (peak == heat)
        else:
            cand = heat
        b, _, oh, ow = heat.shape
        flat = cand.reshape(b, -1)
        if nms:
            k = min(c.pre_max, n_cls * oh * ow)
        else:  # every cell above the threshold: no top-K cap on the near-duplicates
            k = int((flat > score_thresh).sum(dim=1).max()) if b else 0
        scores, idx = flat.topk(k, dim=1)
        if isinstance(nms_iou, (int, float)):
            ious = [float(nms_iou)] * n_cls
        else:
            ious = [float(v) for v in nms_iou]
            if len(ious) != n_cls:
                raise ConfigError(f"nms_iou needs one value per class ({n_cls}), got {len(ious)}")
        cell = c.pillar_size * c.head_stride
        out: list[Detections] = []
        for i in range(b):
            keep = scores[i] > score_thresh
            s = scores[i][keep]
            ii = idx[i][keep]
            if len(s) == 0:
                out.append(Detections.empty(n_cls))
                continue
            cls = ii // (oh * ow)
            pix = ii % (oh * ow)
            row, col = pix // ow, pix % ow
            r = reg[i][:, row, col].T  # (K, 8)
            x = (col.float() + r[:, 0]) * cell + c.x_range[0]
            y = (row.float() + r[:, 1]) * cell + c.y_range[0]
            dims = torch.exp(r[:, 3:6].clamp(-5, 5))
            half = 0.5 * torch.atan2(r[:, 6], r[:, 7])  # heading mod pi, in (-pi/2, pi/2]
            want = r[:, N_REG:].argmax(dim=1)
            have = torch.remainder(half - DIR_OFFSET, 2 * math.pi).div(math.pi).floor().clamp(0, 1).long()
            yaw = half + math.pi * (have != want).float()
            yaw = torch.remainder(yaw + math.pi, 2 * math.pi) - math.pi
            boxes = torch.stack([x, y, r[:, 2], dims[:, 0], dims[:, 1], dims[:, 2], yaw], 1).numpy().astype(np.float32)
            probs = heat[i][:, row, col].T.numpy().astype(np.float32)
            s = s.numpy().astype(np.float32)
            cls = cls.numpy().astype(np.int64)
            if nms:
                kept = []
                for ci in range(n_cls):
                    sel = np.nonzero(cls == ci)[0]
                    if len(sel) == 0:
                        continue
                    k_idx = rotated_nms(boxes[sel].astype(np.float64), s[sel], ious[ci])
                    kept.append(sel[k_idx])
                sel = np.concatenate(kept) if kept else np.zeros(0, np.int64)
                sel = sel[np.argsort(-s[sel], kind="stable")]
            else:
                sel = np.arange(len(s))
            sel = sel[:max_dets]
            sc = s[sel]
            out.append(
                Detections(
                    boxes=boxes[sel],
                    labels=cls[sel],
                    scores=sc,
                    class_probs=probs[sel],
                    cls_loss=(-np.log(np.clip(sc, 1e-12, 1.0))).astype(np.float32),
                )
            )
        return out
