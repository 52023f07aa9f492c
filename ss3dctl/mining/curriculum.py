"""The adaptive sample-selection curriculum setups of SS3D++ (Sec. "Adaptive Sample Selection").

Pure functions, no I/O:

- :func:`histogram_breakpoint` sets lambda_u (classification loss) and lambda_v (consistency loss)
  per class: histogram the values, find the adjacent-bin pair where the frequency falls fastest
  and put the threshold between them (the blue arrow of the paper's Fig. "his");
- :func:`density_threshold` is the linear density curriculum lambda_k(t) of Eq. (con:linear),
  with T_down = ``down_fraction`` * T (the paper's 4/5). It never rises: d0 is floored at d_min and
  t is clamped at T_down, so lambda_k(t) falls from d0 to d_min and stays there (as written, the
  formula climbs above d_min after T_down whenever d0 < d_min); :func:`density_schedule` lists it;
- :func:`initial_density` is d_0 of Eq. (con:init): the mean point count of the pretrained
  detector's boxes, per class; :func:`floor_d0` the floor every d0 gets (a class the detector
  never found: the annotated instances' mean density; none of those either: d_min; never below d_min).

``DEFAULT_D_MIN`` and ``DOWN_FRACTION`` are the one place of those defaults (mine's and
init-density's; the loop's settings read D_MIN_* and DOWN_FRACTION from here).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ss3dctl.errors import ConfigError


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


# d_min per class: the density (points inside the box) of the hardest instances mined at the end.
DEFAULT_D_MIN: tuple[tuple[str, float], ...] = (("Car", 10.0), ("Pedestrian", 5.0), ("Cyclist", 5.0))
DOWN_FRACTION = 0.8  # T_down = 4/5 of the rounds (the paper)


def check_density_config(d_min, down_fraction: float) -> None:
    """Refuse a d_min that misses a class or is not a finite number >= 0, and a down_fraction
    outside (0, 1] (T_down lies within the run)."""
    from ss3dctl.tables.common import CLASSES

    given = dict(d_min)
    for c in CLASSES:
        v = given.get(c)
        if v is None or not np.isfinite(float(v)) or float(v) < 0:
            raise ConfigError(f"density curriculum: d_min for {c} must be a number >= 0, got {v!r}")
    if not 0.0 < float(down_fraction) <= 1.0:
        raise ConfigError(f"density curriculum: down_fraction must be in (0, 1], got {down_fraction}")


def density_threshold(d0: float, d_min: float, t: int, total_rounds: int, down_fraction: float = DOWN_FRACTION) -> float:
    """lambda_k(t) = max(d_min, d0 - (d0 - d_min) * t / T_down), T_down = down_fraction * T, with
    d0 floored at d_min and t clamped to [0, T_down]: non-increasing in t, within [d_min, max(d0, d_min)]."""
    if not down_fraction > 0:
        raise ConfigError(f"the density curriculum's down_fraction must be > 0, got {down_fraction}")
    d_min = float(d_min)
    d0 = max(float(d0), d_min) if np.isfinite(d0) else d_min
    t_down = max(down_fraction * total_rounds, 1e-9)
    progress = min(max(float(t), 0.0) / t_down, 1.0)
    return float(max(d_min, d0 - (d0 - d_min) * progress))


def density_schedule(d0: float, d_min: float, total_rounds: int, down_fraction: float = DOWN_FRACTION) -> list[float]:
    """lambda_k(t) for t = 1..T (what the curriculum does over the rounds a run has)."""
    return [density_threshold(d0, d_min, t, total_rounds, down_fraction) for t in range(1, int(total_rounds) + 1)]


def floor_d0(detected: float | None, annotated: float | None, d_min: float) -> tuple[float, str]:
    """d0 of one class and where it came from: the detector's mean density; where the detector found
    no box of the class, the annotated instances' mean density; where neither exists, d_min. Never
    below d_min (a start below the end would make the curriculum rise)."""
    for value, source in ((detected, "detector"), (annotated, "annotated")):
        if value is not None and np.isfinite(value) and value > 0:
            if value < d_min:
                return float(d_min), f"{source} (floored at d_min)"
            return float(value), source
    return float(d_min), "d_min"


def initial_density(labels: np.ndarray, num_points: np.ndarray, classes: tuple[str, ...], fallback: float = 0.0) -> dict[str, float]:
    """d_0 per class: mean points inside the pretrained detector's boxes of that class."""
    labels = np.asarray(labels, dtype=object)
    num_points = np.asarray(num_points, dtype=np.float64)
    out = {}
    for c in classes:
        mask = labels == c
        out[c] = float(num_points[mask].mean()) if mask.any() else float(fallback)
    return out


def d0_values(data, classes) -> dict[str, float] | None:
    """d0 per class from the content of an init-density file (``{"d0": {class: value}}``), or None
    unless every class of ``classes`` has a finite d0 >= 0 (what mine reads and check-run checks)."""
    d0 = data.get("d0") if isinstance(data, dict) else None
    if not isinstance(d0, dict):
        return None
    values = {}
    for c in classes:
        v = d0.get(c)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or v < 0:
            return None
        values[c] = float(v)
    return values
