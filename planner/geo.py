"""The local ENU frame of a field: WGS84 lat/lon to east/north metres and back (pymap3d).

A field's frame is anchored at :func:`mean_origin` of its points: the geodetic point under
their mean in Earth-centred (ECEF) coordinates. Unlike the plain mean of the longitudes it is
right across the 180th meridian (where 179.9999 and -179.9999 average to 180, not 0) and near
the poles (where longitudes fan out), see docs/field-file.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pymap3d

__all__ = ["LocalFrame", "mean_origin", "wrap_lon"]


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


def wrap_lon(lon_deg: float | np.ndarray) -> np.ndarray:
    """Longitudes wrapped into [-180, 180) (180 itself stays 180).

    Examples
    --------
    >>> [float(x) for x in wrap_lon(np.array([181.0, -181.0, 180.0, -180.0]))]
    [-179.0, 179.0, 180.0, -180.0]
    """
    lon = np.asarray(lon_deg, dtype=float)
    out = (lon + 180.0) % 360.0 - 180.0
    return np.where((out == -180.0) & (lon > 0), 180.0, out)


def mean_origin(lat_deg: np.ndarray | list[float],
                lon_deg: np.ndarray | list[float]) -> tuple[float, float]:
    """The centre of a set of geodetic points, as (lat, lon) degrees.

    The points are taken to ECEF on the WGS84 ellipsoid, averaged, and the mean is taken
    back to geodetic coordinates (its height is dropped). For a field this is the point of
    the ellipsoid under the centroid of its corners: right across the 180th meridian and
    near the poles, where the arithmetic mean of the longitudes is not (two boxes either
    side of 180 average to longitude 0, the other side of the Earth).

    Parameters
    ----------
    lat_deg, lon_deg : array_like
        Latitudes and longitudes (degrees), at least one point.

    Returns
    -------
    (lat, lon) : tuple of float
        Degrees; the longitude in [-180, 180].

    Examples
    --------
    >>> lat, lon = mean_origin([0.0, 0.0], [179.999, -179.999])
    >>> round(lat, 9), round(abs(lon), 9)
    (0.0, 180.0)
    >>> [round(v, 6) for v in mean_origin([45.0, 45.002], [7.0, 7.002])]
    [45.001, 7.001]
    """
    lat = np.asarray(lat_deg, dtype=float).ravel()
    lon = np.asarray(lon_deg, dtype=float).ravel()
    if lat.size == 0 or lat.shape != lon.shape:
        raise ValueError("mean_origin needs as many latitudes as longitudes, at least one")
    x, y, z = pymap3d.geodetic2ecef(lat, lon, np.zeros_like(lat))
    mx, my, mz = float(np.mean(x)), float(np.mean(y)), float(np.mean(z))
    if math.hypot(mx, my) < 1e-9 * max(abs(mz), 1.0):
        # the centre is on the polar axis: the pole itself (any longitude; take the mean's)
        return (90.0 if mz > 0 else -90.0), float(wrap_lon(float(np.mean(lon))))
    la, lo, _h = pymap3d.ecef2geodetic(mx, my, mz)
    return float(la), float(wrap_lon(float(lo)))
