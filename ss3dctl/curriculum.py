"""The adaptive sample-selection curriculum setups of SS3D++ (Sec. "Adaptive Sample Selection").

Pure functions, no I/O:

- :func:`histogram_breakpoint` sets lambda_u (classification loss) and lambda_v (consistency loss)
  per class: histogram the values, find the adjacent-bin pair where the frequency falls fastest
  and put the threshold between them (the blue arrow of the paper's Fig. "his");
- :func:`density_threshold` is the linear density curriculum lambda_k(t) of Eq. (con:linear);
- :func:`initial_density` is d_0 of Eq. (con:init): the mean point count of the pretrained
  detector's boxes, per class.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Breakpoint:
    """A histogram and the threshold found on it. Values below ``threshold`` are selected."""

    threshold: float
    counts: np.ndarray  # (bins,)
    edges: np.ndarray  # (bins + 1,)
    drop_bin: int  # the fall is from bin drop_bin to drop_bin + 1; -1 if no histogram

    def to_dict(self) -> dict:
        return {
            "threshold": float(self.threshold),
            "counts": [int(c) for c in self.counts],
            "edges": [float(e) for e in self.edges],
            "drop_bin": int(self.drop_bin),
        }


def histogram_breakpoint(values: np.ndarray, bins: int = 20, value_range: tuple[float, float] | None = None, min_count: int = 4) -> Breakpoint:
    """Threshold at the steepest frequency fall between adjacent histogram bins.

    ``values`` are "lower is better" quantities (a loss): most confident candidates pile up in the
    first bins, and the threshold is the edge after the bin whose count drops most to the next one.
    With fewer than ``min_count`` values there is no histogram to read, so everything is kept
    (threshold +inf); the mining step's other criteria still apply.
    """
    values = np.asarray(values, dtype=np.float64)
    values = values[np.isfinite(values)]
    if len(values) < min_count:
        return Breakpoint(float("inf"), np.zeros(0, np.int64), np.zeros(0), -1)
    lo, hi = value_range if value_range is not None else (float(values.min()), float(values.max()))
    if hi <= lo:
        return Breakpoint(float("inf"), np.array([len(values)]), np.array([lo, hi]), -1)
    counts, edges = np.histogram(values, bins=bins, range=(lo, hi))
    drops = counts[:-1] - counts[1:]
    if len(drops) == 0 or drops.max() <= 0:
        # frequency never falls: no breakpoint, keep all
        return Breakpoint(float("inf"), counts, edges, -1)
    i = int(np.argmax(drops))  # first bin of the steepest fall
    return Breakpoint(float(edges[i + 1]), counts, edges, i)


def density_threshold(d0: float, d_min: float, t: int, total_rounds: int, down_fraction: float = 0.8) -> float:
    """lambda_k(t) = max(d_min, d0 - (d0 - d_min) * t / T_down) with T_down = down_fraction * T."""
    t_down = max(down_fraction * total_rounds, 1e-9)
    return float(max(d_min, d0 - (d0 - d_min) * t / t_down))


def initial_density(labels: np.ndarray, num_points: np.ndarray, classes: tuple[str, ...], fallback: float = 0.0) -> dict[str, float]:
    """d_0 per class: mean points inside the pretrained detector's boxes of that class."""
    labels = np.asarray(labels, dtype=object)
    num_points = np.asarray(num_points, dtype=np.float64)
    out = {}
    for c in classes:
        mask = labels == c
        out[c] = float(num_points[mask].mean()) if mask.any() else float(fallback)
    return out
