"""WGS84 <-> UTM for one trip, through pyproj.

The zone is fixed by the trip's first fix and kept for the whole trip (and its map), so that
a trip that crosses a zone boundary stays in one metric plane.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pyproj import CRS, Proj, Transformer


def utm_epsg(lat_deg: float, lon_deg: float) -> int:
    zone = int((lon_deg + 180.0) // 6.0) % 60 + 1
    return (32600 if lat_deg >= 0 else 32700) + zone


@dataclass
class UtmProjection:
    epsg: int

    def __post_init__(self) -> None:
        crs = CRS.from_epsg(self.epsg)
        self._fwd = Transformer.from_crs(4326, crs, always_xy=True)
        self._inv = Transformer.from_crs(crs, 4326, always_xy=True)
        self._proj = Proj(crs)

    @staticmethod
    def for_point(lat_deg: float, lon_deg: float) -> UtmProjection:
        return UtmProjection(utm_epsg(lat_deg, lon_deg))

    def forward(self, lat_deg, lon_deg) -> tuple[np.ndarray, np.ndarray]:
        """(lat, lon) degrees -> (easting, northing) metres."""
        x, y = self._fwd.transform(np.asarray(lon_deg, float), np.asarray(lat_deg, float))
        return np.asarray(x, float), np.asarray(y, float)

    def inverse(self, x_m, y_m) -> tuple[np.ndarray, np.ndarray]:
        """(easting, northing) metres -> (lon, lat) degrees: GeoJSON order."""
        lon, lat = self._inv.transform(np.asarray(x_m, float), np.asarray(y_m, float))
        return np.asarray(lon, float), np.asarray(lat, float)

    def convergence_deg(self, lat_deg, lon_deg) -> np.ndarray:
        """Meridian convergence: the angle from grid north to true north, as PROJ defines it.

        A course measured clockwise from true north is, clockwise from grid north,
        ``course - convergence``. (Around Ann Arbor in zone 17N this is about -1.8 degrees.)
        """
        f = self._proj.get_factors(np.asarray(lon_deg, float), np.asarray(lat_deg, float))
        return np.asarray(f.meridian_convergence, float)
