"""WGS-84 <-> local north/east/down about the mission origin, and the
GLOBAL_POSITION_INT wire resolution.

The FCM works in metres about the mission origin (docs/algorithm.md); the
swarm speaks WGS-84 in GLOBAL_POSITION_INT. pymap3d does the geodesy (exact
ellipsoidal transforms, vectorised over numpy arrays). The quantisation helpers
reproduce what a GLOBAL_POSITION_INT can carry (1e-7 deg, 1 mm, 1 cm/s), so
the batch engine's wire-faithful mode and the daemon see the same numbers.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any

import numpy as np
import pymap3d
from numpy.typing import ArrayLike, NDArray

from fcs_companion.errors import ParameterError

__all__ = ["GpiFields", "LocalFrame", "decode_gpi", "encode_gpi"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class LocalFrame:
    """A local tangent plane (NED) anchored at the mission origin.

    Attributes:
        lat_deg, lon_deg: origin [deg, WGS-84].
        alt_m: origin altitude [m, AMSL]; formation altitudes are above it.
    """

    lat_deg: float
    lon_deg: float
    alt_m: float = 0.0

    def __post_init__(self) -> None:
        if not -90.0 <= self.lat_deg <= 90.0:
            raise ParameterError("lat_deg", self.lat_deg, "-90..90")
        if not -180.0 <= self.lon_deg <= 180.0:
            raise ParameterError("lon_deg", self.lon_deg, "-180..180")

    def to_ned(self, lat_deg: ArrayLike, lon_deg: ArrayLike, alt_m: ArrayLike) -> FloatArray:
        """WGS-84 (deg, deg, m AMSL) to (..., 3) north/east/down metres about the origin.

        pymap3d's ``geodetic2ned``, operation for operation (so the same numbers), with the
        origin's half of the work done once per frame: the daemon converts every tick.
        """
        lat = np.radians(np.asarray(lat_deg, dtype=np.float64))
        lon = np.radians(np.asarray(lon_deg, dtype=np.float64))
        x, y, z = _ecef(lat, lon, np.asarray(alt_m, dtype=np.float64))
        x0, y0, z0, sin_lat0, cos_lat0, sin_lon0, cos_lon0 = _origin(self)
        u, v, w = x - x0, y - y0, z - z0
        t = cos_lon0 * u + sin_lon0 * v
        out = np.empty((*np.broadcast(t, w).shape, 3))
        out[..., 0] = -sin_lat0 * t + cos_lat0 * w
        out[..., 1] = -sin_lon0 * u + cos_lon0 * v
        out[..., 2] = -(cos_lat0 * t + sin_lat0 * w)
        return out

    def to_geodetic(self, ned_m: ArrayLike) -> FloatArray:
        """(..., 3) north/east/down metres to (..., 3) lat [deg], lon [deg], alt [m AMSL]."""
        ned = np.asarray(ned_m, dtype=np.float64)
        lat, lon, alt = pymap3d.ned2geodetic(ned[..., 0], ned[..., 1], ned[..., 2],
                                             self.lat_deg, self.lon_deg, self.alt_m)
        return np.stack(np.broadcast_arrays(lat, lon, alt), axis=-1).astype(np.float64)


_WGS84_A = 6378137.0
_WGS84_B = 6356752.31424518  # pymap3d's WGS-84 semi-minor axis


def _ecef(lat: Any, lon: Any, alt: Any) -> tuple[Any, Any, Any]:
    """Geodetic [rad, rad, m] to ECEF [m], as pymap3d's ``geodetic2ecef``."""
    cos_lat = np.cos(lat)
    n = _WGS84_A**2 / np.hypot(_WGS84_A * cos_lat, _WGS84_B * np.sin(lat))
    return ((n + alt) * cos_lat * np.cos(lon), (n + alt) * cos_lat * np.sin(lon),
            (n * (_WGS84_B / _WGS84_A) ** 2 + alt) * np.sin(lat))


@functools.lru_cache(maxsize=16)
def _origin(frame: LocalFrame) -> tuple[float, ...]:
    """A frame's origin in ECEF and the sines and cosines of its latitude and longitude."""
    lat0, lon0 = np.radians(np.float64(frame.lat_deg)), np.radians(np.float64(frame.lon_deg))
    x0, y0, z0 = _ecef(lat0, lon0, np.float64(frame.alt_m))
    return tuple(float(v) for v in (x0, y0, z0, np.sin(lat0), np.cos(lat0), np.sin(lon0), np.cos(lon0)))


@dataclass(frozen=True, slots=True)
class GpiFields:
    """The integer fields of GLOBAL_POSITION_INT that carry a vehicle's state.

    lat/lon [1e-7 deg], alt/relative_alt [mm], vx/vy/vz [cm/s, NED].
    """

    lat: NDArray[np.int64]
    lon: NDArray[np.int64]
    alt: NDArray[np.int64]
    relative_alt: NDArray[np.int64]
    vx: NDArray[np.int64]
    vy: NDArray[np.int64]
    vz: NDArray[np.int64]


def _round(x: FloatArray, scale: float, lo: int, hi: int) -> NDArray[np.int64]:
    return np.clip(np.rint(x * scale), lo, hi).astype(np.int64)


_I32 = (-(2**31), 2**31 - 1)
_I16 = (-(2**15), 2**15 - 1)


def encode_gpi(frame: LocalFrame, pos_ned_m: ArrayLike, vel_ned_mps: ArrayLike) -> GpiFields:
    """Local NED state(s) to the integers a GLOBAL_POSITION_INT carries (rounded to nearest)."""
    geo = frame.to_geodetic(pos_ned_m)
    vel = np.asarray(vel_ned_mps, dtype=np.float64)
    return GpiFields(
        lat=_round(geo[..., 0], 1e7, *_I32),
        lon=_round(geo[..., 1], 1e7, *_I32),
        alt=_round(geo[..., 2], 1e3, *_I32),
        relative_alt=_round(geo[..., 2] - frame.alt_m, 1e3, *_I32),
        vx=_round(vel[..., 0], 1e2, *_I16),
        vy=_round(vel[..., 1], 1e2, *_I16),
        vz=_round(vel[..., 2], 1e2, *_I16),
    )


def decode_gpi(frame: LocalFrame, fields: GpiFields) -> tuple[FloatArray, FloatArray]:
    """GLOBAL_POSITION_INT integers to local (pos_ned_m, vel_ned_mps), each (..., 3)."""
    pos = frame.to_ned(np.asarray(fields.lat) * 1e-7, np.asarray(fields.lon) * 1e-7,
                       np.asarray(fields.alt) * 1e-3)
    vel = np.stack([np.asarray(fields.vx), np.asarray(fields.vy), np.asarray(fields.vz)],
                   axis=-1).astype(np.float64) * 1e-2
    return pos, vel
