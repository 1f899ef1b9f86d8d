"""The local ENU frame of a field: WGS84 lat/lon to east/north metres and back (pymap3d)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pymap3d

__all__ = ["LocalFrame"]


@dataclass(frozen=True)
class LocalFrame:
    """A local tangent-plane (ENU) frame anchored at a geodetic origin.

    Parameters
    ----------
    lat0_deg, lon0_deg : float
        Origin of the frame, WGS84 degrees.
    alt0_m : float
        Ellipsoidal height of the origin (the field is taken as flat at this height).

    Examples
    --------
    >>> f = LocalFrame(45.0, 7.0)
    >>> x, y = f.to_enu(45.0, 7.0)
    >>> round(float(x), 6), round(float(y), 6)
    (0.0, 0.0)
    """

    lat0_deg: float
    lon0_deg: float
    alt0_m: float = 0.0

    def to_enu(self, lat_deg: float | np.ndarray, lon_deg: float | np.ndarray,
               alt_m: float | np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """East and north metres of geodetic points (height defaults to the origin's)."""
        h = self.alt0_m if alt_m is None else alt_m
        e, n, _u = pymap3d.geodetic2enu(lat_deg, lon_deg, h, self.lat0_deg, self.lon0_deg,
                                        self.alt0_m)
        return np.asarray(e, dtype=float), np.asarray(n, dtype=float)

    def to_enu3(self, lat_deg: float, lon_deg: float, alt_m: float) -> tuple[float, float, float]:
        """East, north, up metres of one geodetic point."""
        e, n, u = pymap3d.geodetic2enu(lat_deg, lon_deg, alt_m, self.lat0_deg, self.lon0_deg,
                                       self.alt0_m)
        return float(e), float(n), float(u)

    def to_geodetic(self, x_m: float | np.ndarray, y_m: float | np.ndarray,
                    z_m: float | np.ndarray = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Latitude and longitude (degrees) of local points."""
        lat, lon, _h = pymap3d.enu2geodetic(x_m, y_m, z_m, self.lat0_deg, self.lon0_deg,
                                            self.alt0_m)
        return np.asarray(lat, dtype=float), np.asarray(lon, dtype=float)
