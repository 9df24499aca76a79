"""MAVLink connection URLs as pymavlink / MAVProxy write them (checked before any socket opens)."""

from __future__ import annotations

from autonomy.errors import UserError

URL_SCHEMES = ("udpin", "udpout", "udp", "tcp", "tcpin")


def check_url(url: str) -> None:
    """Raise a UserError unless `url` is SCHEME:HOST:PORT with a scheme from URL_SCHEMES."""
    scheme, sep, rest = url.partition(":")
    host, sep2, port = rest.rpartition(":")
    if not sep or scheme not in URL_SCHEMES or not sep2 or not host or not port.isdigit() \
            or not 0 <= int(port) <= 65535:
        raise UserError(f"bad MAVLink URL {url!r}: expected one of "
                        f"{', '.join(s + ':HOST:PORT' for s in URL_SCHEMES)}")
