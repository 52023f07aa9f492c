"""The alternative CPU kernels of the pillar detector (detector/conv_ops.py): the same arithmetic as
the dense convolutions they replace, exact in float64 and equal to rounding in float32 on a real
batch; switchable (PillarConfig.kernels, --kernel, KERNELS) and off by default."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from click.testing import CliRunner
from torch import nn

from ss3dctl.cli import main
from ss3dctl.detector import conv_ops
from ss3dctl.detector.base import Sample, load_detector
from ss3dctl.detector.conv_ops import WgradConv2d, conv_weight_grad, sparse_conv
from ss3dctl.detector.fit import pretrain, train
from ss3dctl.detector.pillars import PillarConfig, PillarDetector, PillarNet
from ss3dctl.errors import ConfigError
from tests.test_detector import TINY, make_scene, tiny_train_config, write_toy_dataset

BOTH = ("gemm-wgrad", "sparse-first-conv")


@pytest.mark.parametrize("chunk", [16, conv_ops._CHUNK])  # the batched chunks and the remainder, or the remainder alone
@pytest.mark.parametrize("kernel,stride,hw", [(3, 1, (13, 11)), (3, 2, (13, 11)), (3, 2, (12, 10)), (1, 1, (7, 5)), (5, 1, (9, 8)),
                                             (3, 2, (1, 2))])
def test_weight_grad_as_gemms_is_the_convolutions(kernel, stride, hw, chunk, monkeypatch):
    monkeypatch.setattr(conv_ops, "_CHUNK", chunk)
    gen = torch.Generator().manual_seed(kernel * 10 + stride)
    x = torch.randn(2, 5, *hw, generator=gen, dtype=torch.float64)
    w = torch.randn(4, 5, kernel, kernel, generator=gen, dtype=torch.float64, requires_grad=True)
    y = F.conv2d(x, w, stride=stride, padding=kernel // 2)
    g = torch.randn(y.shape, generator=gen, dtype=torch.float64)
    (ref,) = torch.autograd.grad(y, w, g)
    for layout in (torch.contiguous_format, torch.channels_last):
        got = conv_weight_grad(g.contiguous(memory_format=layout), x.contiguous(memory_format=layout), kernel, stride, kernel // 2)
        assert got.shape == ref.shape and torch.allclose(got, ref, rtol=0, atol=1e-12)


def test_wgrad_conv_module_gives_the_same_gradients_and_state():
    torch.manual_seed(0)
    plain = nn.Conv2d(6, 4, 3, stride=2, padding=1, bias=True).double()
    mine = WgradConv2d(6, 4, 3, stride=2, padding=1, bias=True).double()
    mine.load_state_dict(plain.state_dict())
    assert list(mine.state_dict()) == list(plain.state_dict())
    x = torch.randn(2, 6, 9, 10, dtype=torch.float64)
    grads = []
    for conv in (plain, mine):
        xi = x.clone().requires_grad_(True)
        conv(xi).square().sum().backward()
        grads.append((xi.grad, conv.weight.grad, conv.bias.grad))
    for a, b in zip(*grads):
        assert torch.allclose(a, b, rtol=0, atol=1e-10)
    with torch.no_grad():  # inference: the ordinary convolution
        assert torch.equal(mine(x), plain(x))


def _canvas(pillars, rows, batch, ny, nx):
    flat = pillars.new_zeros(batch * ny * nx, pillars.shape[1]).index_copy(0, rows, pillars)
    return flat.view(batch, ny, nx, -1).permute(0, 3, 1, 2)


@pytest.mark.parametrize("stride,grid", [(2, (25, 22)), (2, (24, 21)), (1, (9, 7))])
def test_sparse_first_conv_is_the_dense_conv_of_the_canvas(stride, grid):
    gen = torch.Generator().manual_seed(stride)
    batch, c, (ny, nx) = 3, 6, grid
    conv = nn.Conv2d(c, 5, 3, stride=stride, padding=1, bias=False).double()
    cells = torch.randperm(batch * ny * nx, generator=gen)[: batch * ny * nx // 8]
    corners = torch.tensor([0, nx - 1, (ny - 1) * nx, ny * nx - 1, batch * ny * nx - 1])  # the borders, whatever the draw
    rows = torch.unique(torch.cat([cells, corners]))
    pillars = torch.rand(len(rows), c, generator=gen, dtype=torch.float64)
    results = []
    for dense in (True, False):
        p = pillars.clone().requires_grad_(True)
        conv.zero_grad()
        y = conv(_canvas(p, rows, batch, ny, nx)) if dense else sparse_conv(p, rows, batch, (ny, nx), conv)
        g = torch.randn(y.shape, generator=torch.Generator().manual_seed(9), dtype=torch.float64)
        y.backward(g)
        results.append((y.detach(), p.grad, conv.weight.grad.clone()))
    for a, b in zip(*results):
        assert a.shape == b.shape and torch.allclose(a, b, rtol=0, atol=1e-12)


def _samples(n=2):
    out = []
    for i in range(n):
        scene, boxes, labels = make_scene(i)
        out.append(Sample(points=scene.points, boxes=boxes, labels=np.array([0, 0, 1, -1][: len(labels)]), scene_id=scene.scene_id))
    return out


def test_the_detector_with_each_kernel_computes_the_same_step():
    # float64 end to end (the pillar pooling's torch path): every kernel is the same arithmetic.
    base = PillarDetector(PillarConfig(size="micro", **TINY))
    batch = base.make_batch(_samples())
    ref = None
    for kernels in ((), ("gemm-wgrad",), ("sparse-first-conv",), BOTH):
        net = PillarNet(dataclasses.replace(base.config, kernels=kernels))
        net.load_state_dict(base.module.state_dict())
        net = net.double().train()
        hm, reg = net(batch.feats.double(), batch.point_pillar, batch.pillar_rows, batch.batch_size)
        (hm.square().mean() + reg.square().mean()).backward()
        got = [hm.detach(), reg.detach()] + [p.grad for p in net.parameters()]
        if ref is None:
            ref = got
            continue
        for a, b in zip(ref, got):
            assert torch.allclose(a, b, rtol=1e-9, atol=1e-12), kernels


def test_fp32_loss_is_the_same_to_rounding():
    base = PillarDetector(PillarConfig(size="micro", **TINY))
    batch = base.make_batch(_samples())
    other = PillarDetector(dataclasses.replace(base.config, kernels=BOTH))
    other.module.load_state_dict(base.module.state_dict())
    losses = []
    for det in (base, other):
        det.module.train()
        loss, _ = det.loss(batch)
        loss.backward()
        losses.append(float(loss.detach()))
    assert losses[0] == pytest.approx(losses[1], rel=1e-5)
    for a, b in zip(base.module.parameters(), other.module.parameters()):
        assert torch.allclose(a.grad, b.grad, rtol=1e-3, atol=1e-5 * float(a.grad.abs().max()) + 1e-8)


def test_kernels_are_checked_and_off_by_default():
    assert PillarConfig().kernels == ()
    assert PillarConfig(kernels=["gemm-wgrad", "gemm-wgrad"]).kernels == ("gemm-wgrad",)
    with pytest.raises(ConfigError, match="unknown kernel 'winograd'"):
        PillarConfig(kernels=("winograd",))
    result = CliRunner().invoke(main, ["pretrain", "somewhere", "--out", "x", "--kernel", "winograd"])
    assert result.exit_code == 2 and "winograd" in result.output


def test_kernels_are_a_runtime_setting_of_the_weights(tmp_path):
    native = PillarDetector(PillarConfig(size="micro", **TINY))
    path = native.save(tmp_path / "native.pt")
    fast = load_detector(path, kernels=BOTH)
    assert fast.config.kernels == BOTH and fast.identity() == native.identity()
    for a, b in zip(native.module.state_dict().values(), fast.module.state_dict().values()):
        assert torch.equal(a, b)
    # Inference from the sparse first convolution: the same detections to rounding.
    clouds = [s.points for s in _samples()]
    for a, b in zip(native.detect(clouds, score_thresh=0.05), fast.detect(clouds, score_thresh=0.05)):
        assert len(a) == len(b) and np.allclose(a.scores, b.scores, atol=1e-5)


def test_training_with_kernels_records_them_and_times_its_phases(tmp_path):
    toy = write_toy_dataset(tmp_path / "toy", 4)
    config = tiny_train_config(epochs=1, detector_options={**TINY, "kernels": BOTH})
    summary = pretrain(toy, tmp_path / "pre", config)
    ident = json.loads((tmp_path / "pre" / "train_config.json").read_text())
    assert ["kernels", list(BOTH)] in ident["train_config"]["detector_options"]
    assert load_detector(tmp_path / "pre" / "student.pt").config.kernels == BOTH
    phases = summary["phase_seconds"]
    assert {"data", "forward", "backward", "optimizer"} <= set(phases) and "ema" not in phases  # pretraining has no teacher
    assert 0 < sum(phases.values()) <= summary["train_seconds"] + 1e-6 and summary["data_cpu_seconds"] > 0
    # A round's training from a native checkpoint: the runtime kernels of detector_options apply, and the EMA is timed.
    native = pretrain(toy, tmp_path / "native", tiny_train_config(epochs=1, time_phases=False))
    assert "phase_seconds" not in native
    summary = train([toy], tmp_path / "round", tmp_path / "native", dataclasses.replace(config, ema_alpha=0.9))
    assert load_detector(tmp_path / "round" / "student.pt").config.kernels == BOTH and "ema" in summary["phase_seconds"]
    # Timing is how a run is executed, not what it is: the same run either way.
    again = pretrain(toy, tmp_path / "native", tiny_train_config(epochs=1, time_phases=True))
    assert again["skipped"] is True


def test_the_multi_tensor_adamw_is_the_per_parameter_loop_bit_for_bit():
    # fit.py asks for foreach=True (on CPU torch would pick the loop): it must not change a weight.
    base = PillarDetector(PillarConfig(size="micro", **TINY))
    batch = base.make_batch(_samples())
    weights = []
    for foreach in (False, True):
        det = PillarDetector(base.config)
        det.module.load_state_dict(base.module.state_dict())
        params = list(det.module.parameters())
        groups = [{"params": [p for p in params if p.ndim > 1], "weight_decay": 0.01}, {"params": [p for p in params if p.ndim <= 1], "weight_decay": 0.0}]
        opt = torch.optim.AdamW(groups, lr=3e-3, betas=(0.9, 0.99), foreach=foreach)
        for _ in range(3):
            loss, _ = det.loss(batch)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        weights.append(det.module.state_dict())
    assert all(torch.equal(weights[0][k], weights[1][k]) for k in weights[0])


def test_sparse_first_conv_under_bf16_autocast_matches_the_autocast_conv():
    gen = torch.Generator().manual_seed(3)
    batch, c, ny, nx = 2, 16, 20, 18
    conv = nn.Conv2d(c, 8, 3, stride=2, padding=1, bias=False)
    rows = torch.randperm(batch * ny * nx, generator=gen)[:120].sort().values
    pillars = torch.rand(120, c, generator=gen)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        dense = conv(_canvas(pillars, rows, batch, ny, nx))
        sparse = sparse_conv(pillars, rows, batch, (ny, nx), conv)
    assert sparse.dtype == dense.dtype == torch.bfloat16
    assert torch.allclose(sparse.float(), dense.float(), rtol=2e-2, atol=2e-2)
