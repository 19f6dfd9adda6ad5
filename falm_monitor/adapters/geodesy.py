"""sensor_msgs/NavSatFix fixes to a local East-North-Up frame (WGS-84).

The ENU frame's origin is the first fix of the replay or of the node (of either
topic, when both are NavSatFix, so that the two share it); it is named
``enu`` in frame checks. One body serves the node (an array of one row) and the
replay (all rows at once).
"""

from __future__ import annotations

import numpy as np

WGS84_A = 6378137.0  # semi-major axis [m]
WGS84_F = 1.0 / 298.257223563  # flattening
_E2 = WGS84_F * (2.0 - WGS84_F)  # first eccentricity squared
ENU_FRAME = "enu"


def geodetic_to_ecef(lla: np.ndarray) -> np.ndarray:
    """(N, 3) latitude, longitude [deg], ellipsoidal altitude [m] -> (N, 3) ECEF [m]."""
    lat = np.radians(lla[:, 0])
    lon = np.radians(lla[:, 1])
    h = lla[:, 2]
    s = np.sin(lat)
    n = WGS84_A / np.sqrt(1.0 - _E2 * s * s)
    c = np.cos(lat)
    return np.stack([(n + h) * c * np.cos(lon), (n + h) * c * np.sin(lon),
                     (n * (1.0 - _E2) + h) * s], axis=1)


def geodetic_to_enu(lla: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """(N, 3) geodetic fixes -> (N, 3) East, North, Up [m] about the geodetic ``origin``."""
    d = geodetic_to_ecef(lla) - geodetic_to_ecef(np.asarray(origin, dtype=float)[None, :])
    lat0, lon0 = np.radians(origin[0]), np.radians(origin[1])
    sl, cl = np.sin(lon0), np.cos(lon0)
    sp, cp = np.sin(lat0), np.cos(lat0)
    east = -sl * d[:, 0] + cl * d[:, 1]
    north = -sp * cl * d[:, 0] - sp * sl * d[:, 1] + cp * d[:, 2]
    up = cp * cl * d[:, 0] + cp * sl * d[:, 1] + sp * d[:, 2]
    return np.stack([east, north, up], axis=1)
