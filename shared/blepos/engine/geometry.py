"""What the filter engine needs of a site: anchors, bounds, walls, the tag's height and the floors."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from blepos.core.geometry import floor_index

__all__ = ["Geometry"]


@dataclass(frozen=True)
class Geometry:
    """What the engine needs of a site: anchors (A, 3), bounds (xmin, xmax, ymin, ymax), walls (W, 4), tag
    height; with two or more floors, the tag's height on each (F,), where floors 1.. start (F - 1,) and the
    loss per floor crossed, dB."""

    anchor_ids: tuple[str, ...]
    anchors_xyz: np.ndarray
    bounds_xy: tuple[float, float, float, float]
    walls: np.ndarray
    height_m: float
    floor_z: tuple[float, ...] = ()
    floor_starts: tuple[float, ...] = ()
    floor_db: float = 0.0

    @classmethod
    def of_site(cls, site) -> "Geometry":
        b = site.bounds
        heights = site.target_heights()
        floors = {}
        if len(heights) >= 2:
            floors = {"floor_z": tuple(float(z) for z in heights), "floor_starts": site.floor_starts(),
                      "floor_db": float(site.floor_attenuation_db)}
        return cls(site.anchor_ids(), site.anchor_positions(), (b.xmin_m, b.xmax_m, b.ymin_m, b.ymax_m),
                   site.walls_array(), float(heights[0]), **floors)

    @property
    def n_floors(self) -> int:
        """Floors the filter chooses between (1 for a site without floors or with one)."""
        return max(1, len(self.floor_z))

    def floor_of(self, z_m) -> np.ndarray:
        """The floor index holding each height (:func:`blepos.core.geometry.floor_index`): (...) -> int (...)."""
        return floor_index(self.floor_starts, z_m)

    def wall_array(self) -> np.ndarray:
        """The walls as (W, 4) floats."""
        return np.asarray(self.walls, float).reshape(-1, 4)
