"""The solar-position library (astral, NOAA algorithm) agrees with pvlib's SPA within 0.1 deg."""

from __future__ import annotations

import math
from datetime import datetime, timedelta, timezone

import numpy as np
import pandas as pd
import pvlib
import pytest

from autonomy.scenario import GeoOrigin
from autonomy.sun import sun_position

PLACES = [GeoOrigin(40.7395, -73.9895), GeoOrigin(-33.87, 151.21), GeoOrigin(64.15, -21.94),
          GeoOrigin(1.29, 103.85)]


@pytest.mark.parametrize("origin", PLACES, ids=["nyc", "sydney", "reykjavik", "singapore"])
def test_astral_matches_pvlib_spa(origin):
    start = datetime(2024, 1, 1, tzinfo=timezone.utc)
    times = [start + timedelta(hours=h) for h in range(0, 366 * 24, 53)]
    ref = pvlib.solarposition.get_solarposition(pd.DatetimeIndex(times), origin.lat_deg,
                                                origin.lon_deg, altitude=0.0)
    checked = 0
    for when, (_, row) in zip(times, ref.iterrows()):
        if row["apparent_elevation"] < 5.0:
            continue             # refraction models differ near the horizon; no UAV flies there
        s = sun_position(origin, when)
        assert math.degrees(s.elevation_rad) == pytest.approx(row["apparent_elevation"], abs=0.1)
        d_az = (math.degrees(s.azimuth_rad) - row["azimuth"] + 180.0) % 360.0 - 180.0
        # Azimuth is ill-conditioned right under a zenith sun; scale the bound accordingly.
        assert abs(d_az) * math.cos(math.radians(row["apparent_elevation"])) < 0.1
        checked += 1
    assert checked > 20
    assert np.isfinite(ref["azimuth"]).all()
