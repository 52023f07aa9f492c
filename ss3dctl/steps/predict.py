"""``predict``: a checkpoint over a dataset's scenes shards -> aligned ``predictions`` shards.

The step entry point: it resolves the device and runs :class:`ss3dctl.detector.infer.PredictStep`
(the per-shard inference, keyed by the checkpoint's and the scenes' content) on the step engine.
With ``nonms_out`` the same forward pass also writes the no-NMS predictions break-background reads.
"""

from __future__ import annotations

import time
from pathlib import Path

from ss3dctl.detector.infer import PredictConfig, PredictStep
from ss3dctl.engine.executor import ExecutorConfig
from ss3dctl.engine.pipeline import run_step
from ss3dctl.steps.break_background import TAU_LOW

__all__ = ["PredictConfig", "predict"]


def predict(dataset: Path, model: Path, out: Path, config: PredictConfig = PredictConfig(), nonms_out: Path | None = None,
            nonms_score_thresh: float = TAU_LOW, executor: ExecutorConfig = ExecutorConfig(), force: bool = False,
            device: str = "auto") -> dict:
    """Predict every scene of ``dataset`` with the checkpoint ``model`` into ``OUT/predictions``
    (and, with ``nonms_out``, the no-NMS pass of the same forward pass into ``NONMS/predictions``,
    boxes down to break-background's tau_low)."""
    from ss3dctl.detector.base import resolve_device

    step = PredictStep(None, Path(model), dataset, out, config, nonms_out, nonms_score_thresh, resolve_device(device))
    t0 = time.perf_counter()
    summary = run_step(step, executor, force=force)
    if summary.get("finalized"):
        seconds = time.perf_counter() - t0
        summary.update(skipped=summary["shards_written"] == 0, shards_skipped=summary["shards_reused"],
                       scenes_per_s=summary["scenes"] / max(seconds, 1e-9))
    return summary
