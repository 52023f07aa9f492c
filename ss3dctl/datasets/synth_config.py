"""Settings of ``ss3dctl synth`` (:class:`SynthConfig`): the sensor, the sequences and the world.

A world that names a sensor pattern (``WorldConfig.sensor``, :mod:`ss3dctl.datasets.sensors`) scans
with it: the config's sensor fields take the pattern's values (a field set to anything else than its
default or the pattern's value is refused), so ``to_dict`` records the sensor that made the scenes."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from ss3dctl.datasets.sensors import SensorPattern, sensor_named
from ss3dctl.datasets.world import WORLDS, WorldConfig
from ss3dctl.errors import ConfigError
from ss3dctl.tables.scenes import DEFAULT_SCENES_PER_SHARD

__all__ = ["SynthConfig"]


@dataclass(frozen=True)
class SynthConfig:
    """Settings of ``ss3dctl synth`` (immutable; every field is a plain number or a pair)."""

    scenes: int = 100
    seed: int = 0
    frames_per_sequence: int = 5
    scenes_per_shard: int = DEFAULT_SCENES_PER_SHARD
    # Sensor.
    beams: int = 64
    elevation_deg: tuple[float, float] = (-24.9, 2.0)
    azimuth_resolution_deg: float = 0.2
    azimuth_fov_deg: float = 360.0  # centred on +x; 180 = the front half
    max_range: float = 80.0
    sensor_height: float = 1.73
    range_noise: float = 0.02  # metres, gaussian sigma along the ray
    dropout: float = 0.05  # fraction of returns dropped at random
    # Scene content (counts per sequence street): the kind world or the harder street world.
    world: WorldConfig = WORLDS["kind"]
    ego_speed: float = 1.0  # metres per frame

    def __post_init__(self) -> None:
        def bad(msg: str):
            raise ConfigError(f"synth config: {msg}")

        if int(self.scenes) < 0:
            bad(f"scenes must be >= 0, got {self.scenes}")
        if int(self.seed) < 0:
            bad(f"seed must be >= 0, got {self.seed}")
        if int(self.frames_per_sequence) < 1:
            bad(f"frames_per_sequence must be >= 1, got {self.frames_per_sequence}")
        if int(self.scenes_per_shard) < 1:
            bad(f"scenes_per_shard must be >= 1, got {self.scenes_per_shard}")
        if int(self.beams) < 1:
            bad(f"beams must be >= 1, got {self.beams}")
        lo, hi = self.elevation_deg
        if not -90.0 < lo <= hi < 90.0:
            bad(f"elevation_deg must satisfy -90 < min <= max < 90, got {self.elevation_deg}")
        if not 0.0 < self.azimuth_resolution_deg <= 10.0:
            bad(f"azimuth_resolution_deg must be in (0, 10], got {self.azimuth_resolution_deg}")
        if not 0.0 < self.azimuth_fov_deg <= 360.0:
            bad(f"azimuth_fov_deg must be in (0, 360], got {self.azimuth_fov_deg}")
        if not self.max_range > 1.0:
            bad(f"max_range must be > 1 m, got {self.max_range}")
        if not self.sensor_height > 0.0:
            bad(f"sensor_height must be > 0, got {self.sensor_height}")
        if not self.range_noise >= 0.0:
            bad(f"range_noise must be >= 0, got {self.range_noise}")
        if not 0.0 <= self.dropout < 1.0:
            bad(f"dropout must be in [0, 1), got {self.dropout}")
        if not isinstance(self.world, WorldConfig):
            bad(f"world must be a WorldConfig, got {type(self.world).__name__}")
        if not self.ego_speed >= 0.0:
            bad(f"ego_speed must be >= 0, got {self.ego_speed}")
        sensor = self.sensor_pattern()
        if sensor is not None:
            self._take_sensor(sensor)

    def _take_sensor(self, sensor: SensorPattern) -> None:
        """Set the sensor fields to the world's pattern (a frozen dataclass: object.__setattr__)."""
        el = sensor.elevations_deg
        values = {"beams": sensor.beams, "elevation_deg": (float(min(el)), float(max(el))),
                  "azimuth_resolution_deg": sensor.azimuth_resolution_deg, "sensor_height": sensor.height,
                  "range_noise": sensor.range_noise, "dropout": sensor.dropout}
        defaults = {f.name: f.default for f in dataclasses.fields(self)}
        for name, value in values.items():
            mine = getattr(self, name)
            if mine != defaults[name] and mine != value:
                raise ConfigError(f"synth config: world sensor {sensor.name} sets {name} = {value}, got {mine}")
            object.__setattr__(self, name, value)

    def sensor_pattern(self) -> SensorPattern | None:
        """The world's named beam pattern, or None (the config's own evenly spaced beams)."""
        return sensor_named(self.world.sensor) if self.world.sensor else None

    @property
    def n_columns(self) -> int:
        return max(1, int(round(self.azimuth_fov_deg / self.azimuth_resolution_deg)))

    @property
    def n_shards(self) -> int:
        return (int(self.scenes) + int(self.scenes_per_shard) - 1) // int(self.scenes_per_shard)

    def elevations(self) -> np.ndarray:
        sensor = self.sensor_pattern()
        if sensor is not None:
            return sensor.elevations()
        return np.deg2rad(np.linspace(self.elevation_deg[0], self.elevation_deg[1], int(self.beams)))

    def to_dict(self) -> dict:
        out = {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(self).items()}
        out["world"] = self.world.to_dict()
        return out
