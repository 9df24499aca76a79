"""`sunpatrol import-geojson FILE --origin LAT,LON`: GeoJSON/OSM footprints -> scenario YAML."""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass
from pathlib import Path

from autonomy.errors import UserError
from autonomy.geojson import DEFAULT_HEIGHT_M, DEFAULT_LEVEL_HEIGHT_M

HELP = ("Turn a GeoJSON / OpenStreetMap export into scenario buildings in local metres "
        "(prints the counts kept/defaulted/skipped, writes a YAML snippet).")


@dataclass(frozen=True)
class ImportConfig:
    geojson_path: Path
    lat_deg: float
    lon_deg: float
    default_height_m: float = DEFAULT_HEIGHT_M
    level_height_m: float = DEFAULT_LEVEL_HEIGHT_M
    out_path: Path | None = None


def _origin(text: str) -> tuple[float, float]:
    parts = text.split(",")
    try:
        lat, lon = (float(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected LAT,LON in degrees, got {text!r}") from None
    if not (math.isfinite(lat) and math.isfinite(lon) and -90 <= lat <= 90 and -180 <= lon <= 180):
        raise argparse.ArgumentTypeError(f"LAT must be in [-90, 90] and LON in [-180, 180]: {text!r}")
    return lat, lon


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a positive number of metres, got {text!r}")
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("geojson", metavar="FILE", help="GeoJSON FeatureCollection (lon/lat WGS-84)")
    parser.add_argument("--origin", required=True, type=_origin, metavar="LAT,LON",
                        help="geographic point of the local frame's (0, 0), degrees")
    parser.add_argument("--default-height", type=_positive, default=DEFAULT_HEIGHT_M, metavar="M",
                        help=f"height of untagged buildings (default {DEFAULT_HEIGHT_M:g} m)")
    parser.add_argument("--level-height", type=_positive, default=DEFAULT_LEVEL_HEIGHT_M,
                        metavar="M", help="metres per building:levels when there is no height "
                                          f"(default {DEFAULT_LEVEL_HEIGHT_M:g} m)")
    parser.add_argument("--out", type=Path, metavar="FILE",
                        help="write the YAML snippet here (default: standard output)")


def run(args: argparse.Namespace) -> int:
    lat, lon = args.origin
    return main(ImportConfig(Path(args.geojson), lat, lon, args.default_height,
                             args.level_height, args.out))


def main(config: ImportConfig) -> int:
    from autonomy.geojson import import_buildings
    from autonomy.scenario import GeoOrigin
    from autonomy.scenario_load import buildings_yaml

    origin = GeoOrigin(config.lat_deg, config.lon_deg)
    result = import_buildings(config.geojson_path, origin, default_height_m=config.default_height_m,
                              level_height_m=config.level_height_m)
    header = [f"buildings imported from {config.geojson_path} around origin "
              f"{config.lat_deg:.7f},{config.lon_deg:.7f} (local east/north metres)",
              result.summary()]
    text = buildings_yaml(result.buildings, header, origin=origin)
    if config.out_path is None:
        sys.stdout.write(text)
    else:
        try:
            config.out_path.write_text(text, encoding="utf-8")
        except OSError as exc:
            raise UserError(f"{config.out_path}: cannot write: {exc.strerror or exc}") from None
    print(result.summary(), file=sys.stderr if config.out_path is None else sys.stdout)
    return 0
