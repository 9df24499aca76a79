"""Sun direction over a mission: fixed (the paper's case) or from date-time and place.

astral implements NOAA's solar-position algorithm in pure Python (agrees with pvlib's SPA to
about 0.01 deg, checked in the tests) without pulling pandas and scipy onto a companion computer.
"""

from __future__ import annotations

import math
from datetime import datetime, timedelta, timezone

from astral import Observer
from astral import sun as astral_sun

from autonomy.errors import ScenarioError
from autonomy.scenario import GeoOrigin, SunSpec, SunState


def parse_utc(text: str) -> datetime:
    """An ISO-8601 date-time; a naive one is taken as UTC."""
    try:
        when = datetime.fromisoformat(text.replace("Z", "+00:00"))
    except ValueError as exc:
        raise ScenarioError(f"not an ISO-8601 date-time: {text!r}") from exc
    return when if when.tzinfo else when.replace(tzinfo=timezone.utc)


def sun_position(origin: GeoOrigin, when: datetime) -> SunState:
    observer = Observer(latitude=origin.lat_deg, longitude=origin.lon_deg, elevation=0.0)
    return SunState(math.radians(astral_sun.azimuth(observer, when)),
                    math.radians(astral_sun.elevation(observer, when)))


def sun_at(spec: SunSpec, origin: GeoOrigin, t_s: float) -> SunState:
    """The sun at mission time t (seconds from start). A varying sun is sampled every
    `update_period_s` so that shadow polygons can be cached per period."""
    if spec.fixed is not None:
        return spec.fixed
    if spec.start_utc_iso is None:
        raise ScenarioError("sun needs either azimuth/elevation or a start date-time")
    start = parse_utc(spec.start_utc_iso)
    if not spec.varying:
        return sun_position(origin, start)
    period = spec.update_period_s
    t_q = math.floor(max(0.0, t_s) / period) * period
    return sun_position(origin, start + timedelta(seconds=t_q))
