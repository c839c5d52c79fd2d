"""The local frame on the globe: a fixed origin in latitude/longitude (pure maths)."""

from __future__ import annotations

import math
from dataclasses import dataclass

from pymavlink import mavextra


@dataclass(frozen=True)
class GeoOrigin:
    """Latitude/longitude of the local frame's origin (north = x, east = y)."""

    latitude_deg: float = 63.4400  # Trondheimsfjorden
    longitude_deg: float = 10.4000

    def __post_init__(self) -> None:
        if not (-90 <= self.latitude_deg <= 90 and -180 <= self.longitude_deg <= 180):
            raise ValueError("origin latitude must be in [-90, 90] and longitude in [-180, 180]")

    def to_latlon(self, north_m: float, east_m: float) -> tuple[float, float]:
        """The latitude and longitude (deg) of a local position (pymavlink's gps_offset)."""
        return mavextra.gps_offset(self.latitude_deg, self.longitude_deg, east_m, north_m)

    def to_ne(self, latitude_deg: float, longitude_deg: float) -> tuple[float, float]:
        """The local position (north, east m) of a latitude and longitude: the inverse of
        `to_latlon` (great circle from the origin: distance and initial bearing)."""
        lat1, lat2 = math.radians(self.latitude_deg), math.radians(latitude_deg)
        dlon = math.radians(longitude_deg - self.longitude_deg)
        h = (
            math.sin((lat2 - lat1) / 2) ** 2
            + math.cos(lat1) * math.cos(lat2) * math.sin(dlon / 2) ** 2
        )
        distance = 2 * mavextra.radius_of_earth * math.asin(min(1.0, math.sqrt(h)))
        bearing = math.atan2(
            math.sin(dlon) * math.cos(lat2),
            math.cos(lat1) * math.sin(lat2) - math.sin(lat1) * math.cos(lat2) * math.cos(dlon),
        )
        return distance * math.cos(bearing), distance * math.sin(bearing)
