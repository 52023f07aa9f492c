"""What a synthetic street holds (``ss3dctl synth --world kind|street|yard|yard-crowded``): one frozen config per world.

- ``kind``: the original world (:mod:`ss3dctl.datasets.synth`): cars, pedestrians, cyclists and large
  clutter (buildings, trees, bushes, bins, signs, trailers). The early benchmarks of bench/RESULTS.md were measured on
  it, and its output for a seed is kept byte for byte.
- ``street``: a harder street (:mod:`ss3dctl.datasets.street`). Besides the kind world's content:
  ignored road users (Van, Truck, Bus: written as labels with difficulty -1, as in KITTI), parked rows
  of cars (occlusion), unlabeled confusers of pedestrian and cyclist size (parked bicycles, bicycles
  walked or held by a pedestrian, short poles, sign posts, tree trunks, bins, mailboxes), objects far
  away with few points, and a share of crowded sequences (about 30 objects a scene).
- ``yard``: a suburban street (:mod:`ss3dctl.datasets.yard`) built to differ from the street world
  where it matters: front yards behind hedges, picket fences and low walls, houses, driveways,
  overhanging tree canopies and shrubs with scattered low-intensity returns; street furniture the
  street world never makes (bollards, shopping trolleys, benches, traffic cones, retro-reflective
  signs); trailers, caravans, skip bins, containers, trampolines; hatchbacks, SUVs and estates as
  Car, Van and Person_sitting as ignored labels, children, people with umbrellas or bags, cargo and
  children's bikes; denser scenes; scanned by a 32-beam pattern (``sensor = "vlp32c"``).
- ``yard-crowded``: the yard world with every sequence crowded (20-40 labelled objects a scene).

Counts are inclusive ``(min, max)`` ranges per sequence street; shares are probabilities.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from ss3dctl.errors import ConfigError

__all__ = ["LAYOUTS", "WorldConfig", "WORLDS", "world_named", "world_summary"]

LAYOUTS = ("kind", "street", "yard")
_CROWD = ("crowded_cars", "crowded_pedestrians", "crowded_cyclists")
_RANGES = ("vans", "trucks", "buses", "parked_bicycles", "bike_walkers", "small_clutter", "sitting", "pushers") + _CROWD
_SHARES = ("parked_row", "far", "crowded")
# The counted fields and shares each layout reads; the others must stay at zero.
_USED = {
    "kind": (),
    "street": ("vans", "trucks", "buses", "parked_bicycles", "bike_walkers", "small_clutter") + _CROWD + _SHARES,
    "yard": ("vans", "small_clutter", "sitting", "pushers") + _CROWD + _SHARES,
}
# Fields added after datasets were made with the kind and street worlds: to_dict leaves them out at
# their defaults, so those worlds' settings (and the reuse of their shards) stay as they were.
_ADDED = {"sensor": "", "sitting": (0, 0), "pushers": (0, 0)}


@dataclass(frozen=True)
class WorldConfig:
    """Scene content of a synthetic world (immutable; plain numbers and pairs)."""

    layout: str = "kind"  # which generator builds the street: one of LAYOUTS
    cars: tuple[int, int] = (4, 12)
    pedestrians: tuple[int, int] = (0, 6)
    cyclists: tuple[int, int] = (0, 3)
    clutter: int = 30  # large clutter items (poles, trees, bushes, bins, signs, trailers)
    # Street layout only.
    vans: tuple[int, int] = (0, 0)  # ignored labels (difficulty -1)
    trucks: tuple[int, int] = (0, 0)
    buses: tuple[int, int] = (0, 0)
    parked_bicycles: tuple[int, int] = (0, 0)  # unlabeled, alone or in racks of up to 4
    bike_walkers: tuple[int, int] = (0, 0)  # a Pedestrian walking or standing beside an unlabeled bicycle
    small_clutter: tuple[int, int] = (0, 0)  # unlabeled poles, sign posts, trunks, bins, mailboxes
    parked_row: float = 0.0  # chance a side with a parking strip is lined with parked cars and vans
    far: float = 0.0  # chance an object is placed far away (few points)
    crowded: float = 0.0  # share of sequences with the crowded counts below (about 30 objects)
    crowded_cars: tuple[int, int] = (0, 0)
    crowded_pedestrians: tuple[int, int] = (0, 0)
    crowded_cyclists: tuple[int, int] = (0, 0)
    # Yard layout only.
    sitting: tuple[int, int] = (0, 0)  # Person_sitting on benches (ignored labels, difficulty -1)
    pushers: tuple[int, int] = (0, 0)  # a Pedestrian pushing an unlabeled shopping trolley or pram
    # Any layout: a named beam pattern of ss3dctl.datasets.sensors ("" = SynthConfig's own sensor).
    sensor: str = ""

    def __post_init__(self) -> None:
        def bad(msg: str):
            raise ConfigError(f"synth world: {msg}")

        if self.layout not in LAYOUTS:
            bad(f"layout must be one of {', '.join(LAYOUTS)}, got {self.layout!r}")
        for name in ("cars", "pedestrians", "cyclists") + _RANGES:
            a, b = getattr(self, name)
            if not 0 <= int(a) <= int(b):
                bad(f"{name} must be a (min, max) pair with 0 <= min <= max, got {(a, b)}")
        if int(self.clutter) < 0:
            bad(f"clutter must be >= 0, got {self.clutter}")
        for name in _SHARES:
            if not 0.0 <= float(getattr(self, name)) <= 1.0:
                bad(f"{name} must be in [0, 1], got {getattr(self, name)}")
        unused = [n for n in _RANGES if n not in _USED[self.layout] and tuple(getattr(self, n)) != (0, 0)]
        unused += [n for n in _SHARES if n not in _USED[self.layout] and getattr(self, n)]
        if unused:
            reads = [k for k in LAYOUTS if set(unused) <= set(_USED[k])]
            bad(f"the {self.layout} layout has no {', '.join(unused)}" + (f" (use layout '{reads[0]}')" if reads else ""))
        if self.sensor:
            from ss3dctl.datasets.sensors import sensor_named

            sensor_named(self.sensor)

    def to_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(self).items()
                if not (k in _ADDED and v == _ADDED[k])}


WORLDS: dict[str, WorldConfig] = {
    "kind": WorldConfig(),
    "street": WorldConfig(
        layout="street",
        cars=(4, 10),
        pedestrians=(2, 8),
        cyclists=(1, 4),
        clutter=30,
        vans=(0, 2),
        trucks=(0, 1),
        buses=(0, 1),
        parked_bicycles=(2, 8),
        bike_walkers=(0, 3),
        small_clutter=(10, 20),
        parked_row=0.6,
        far=0.2,
        crowded=0.25,
        crowded_cars=(5, 9),
        crowded_pedestrians=(6, 10),
        crowded_cyclists=(3, 6),
    ),
    # Counts per sequence street; the yard's own placement (ss3dctl.datasets.yard) says where.
    "yard": WorldConfig(
        layout="yard",
        cars=(9, 16),  # denser than the street world (there about 25 labelled objects a scene in all)
        pedestrians=(6, 13),
        cyclists=(2, 7),
        clutter=5,  # trailers, caravans, skip bins, containers, trampolines
        vans=(0, 2),
        small_clutter=(14, 26),  # bollards, trolleys, benches, cones, A-frame and reflective signs, hoops
        sitting=(0, 2),
        pushers=(0, 2),
        parked_row=0.5,
        far=0.12,
        crowded=0.3,
        crowded_cars=(9, 15),
        crowded_pedestrians=(7, 16),
        crowded_cyclists=(4, 9),
        sensor="vlp32c",
    ),
}
WORLDS["yard-crowded"] = dataclasses.replace(WORLDS["yard"], crowded=1.0)


def world_named(name: str) -> WorldConfig:
    if name not in WORLDS:
        raise ConfigError(f"synth: unknown world {name!r} (known: {', '.join(WORLDS)})")
    return WORLDS[name]


def world_summary(stats: list[dict]) -> dict:
    """The summary's ``world`` section from per-scene stats: unlabeled confusers in the evaluated field
    of view per kind, crowded scenes, and labelled objects (Car, Pedestrian, Cyclist) in that field per scene."""
    confusers: dict[str, int] = {}
    for st in stats:
        for kind, n in st["confusers"].items():
            confusers[kind] = confusers.get(kind, 0) + int(n)
    objects = [int(st["objects"]) for st in stats]
    return {"confusers": dict(sorted(confusers.items())), "crowded_scenes": sum(int(st["crowded_scenes"]) for st in stats),
            "objects_per_scene_mean": round(float(np.mean(objects)), 2) if objects else 0.0,
            "objects_per_scene_max": max(objects, default=0)}
