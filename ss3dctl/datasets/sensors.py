"""Named LiDAR beam patterns a synthetic world can scan with (``WorldConfig.sensor``).

The kind and street worlds scan with :class:`~ss3dctl.datasets.synth_config.SynthConfig`'s own
sensor: 64 beams spaced evenly from -24.9 to +2 deg at 1.73 m, like an HDL-64E. A world that names a
pattern here scans with it instead; the pattern is data (an elevation table and a few numbers), the
ray caster is the same (:mod:`ss3dctl.datasets.raycast`). Besides what the caster takes (elevations,
azimuth step, mounting height, range noise, dropout) a pattern has two effects applied to the cast
points (:func:`apply_sensor`):

- ``far_dropout``: extra returns lost with range, ``far_dropout * (r / max_range) ** 2`` (weak echoes
  of far, dark surfaces);
- ``intensity_gamma`` / ``intensity_gain``: another intensity response,
  ``clip(gain * v ** gamma, 0, 1)`` of the material intensity ``v`` (a sensor calibrated otherwise).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ss3dctl.errors import ConfigError

__all__ = ["SENSORS", "SensorPattern", "apply_sensor", "sensor_named"]


@dataclass(frozen=True)
class SensorPattern:
    """A spinning LiDAR: its beam elevations (degrees, any order and spacing) and noise."""

    name: str
    elevations_deg: tuple[float, ...]
    azimuth_resolution_deg: float
    height: float  # mounting height above the ground, metres
    range_noise: float  # gaussian sigma along the ray, metres
    dropout: float  # returns dropped at random, at any range
    far_dropout: float = 0.0  # extra dropout at max range, growing with (r / max_range) ** 2
    intensity_gamma: float = 1.0
    intensity_gain: float = 1.0

    def __post_init__(self) -> None:
        el = np.asarray(self.elevations_deg, np.float64)
        if el.size < 1 or not np.all((el > -90.0) & (el < 90.0)) or len(np.unique(el)) != el.size:
            raise ConfigError(f"sensor {self.name}: elevations must be distinct angles in (-90, 90) deg")
        if not (self.height > 0 and self.range_noise >= 0 and 0 <= self.dropout < 1 and 0 <= self.far_dropout < 1
                and self.intensity_gamma > 0 and self.intensity_gain > 0 and 0 < self.azimuth_resolution_deg <= 10):
            raise ConfigError(f"sensor {self.name}: height, noise, dropout, azimuth step or intensity response out of range")

    @property
    def beams(self) -> int:
        return len(self.elevations_deg)

    def elevations(self) -> np.ndarray:
        """Beam elevations in radians, lowest first."""
        return np.deg2rad(np.sort(np.asarray(self.elevations_deg, np.float64)))


# A 32-beam pattern like a Velodyne VLP-32C: dense (1/3 deg) around the horizon, sparse below
# (-25, -15.6, -11.3 ... deg), 15 deg above; mounted higher (on an SUV's roof rack), noisier.
_VLP32C = (-25.0, -15.639, -11.31, -8.843, -7.254, -6.148, -5.333, -4.667, -4.0, -3.667, -3.333, -3.0, -2.667,
           -2.333, -2.0, -1.667, -1.333, -1.0, -0.667, -0.333, 0.0, 0.333, 0.667, 1.0, 1.333, 1.667, 2.333, 3.333,
           4.667, 7.0, 10.333, 15.0)

SENSORS: dict[str, SensorPattern] = {
    "vlp32c": SensorPattern("vlp32c", _VLP32C, azimuth_resolution_deg=0.2, height=1.95, range_noise=0.03, dropout=0.08,
                            far_dropout=0.25, intensity_gamma=0.6),
}


def sensor_named(name: str) -> SensorPattern:
    if name not in SENSORS:
        raise ConfigError(f"synth: unknown sensor {name!r} (known: {', '.join(SENSORS)})")
    return SENSORS[name]


def apply_sensor(sensor: SensorPattern, pts: np.ndarray, hit: np.ndarray, max_range: float, rng: np.random.Generator):
    """The pattern's range-dependent dropout and intensity response on cast points ``(N, 4)``:
    (points, hit) of the returns kept (a new array; ``pts`` is not changed)."""
    pts = pts.copy()
    if sensor.far_dropout > 0.0 and len(pts):
        r = np.linalg.norm(pts[:, :3].astype(np.float64), axis=1)
        keep = rng.random(len(pts)) >= sensor.far_dropout * np.minimum(r / float(max_range), 1.0) ** 2
        pts, hit = pts[keep], hit[keep]
    if sensor.intensity_gamma != 1.0 or sensor.intensity_gain != 1.0:
        v = sensor.intensity_gain * np.power(pts[:, 3].astype(np.float64), sensor.intensity_gamma)
        pts[:, 3] = np.clip(v, 0.0, 1.0).astype(np.float32)
    return pts, hit
