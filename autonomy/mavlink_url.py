"""MAVLink connection URLs as pymavlink / MAVProxy write them, checked before anything opens.
One check for both sides (the onboard service's `mavlink_url` and `sunpatrol vehicle
--mavlink/--gcs`), so the two accept exactly the same forms:

* `udpin:HOST:PORT`, `udpout:HOST:PORT`, `udp:HOST:PORT`, `tcp:HOST:PORT`, `tcpin:HOST:PORT`;
* a serial device as MAVProxy's `--master` takes it: `DEVICE,BAUD`, e.g. `/dev/ttyUSB0,921600`
  or `/dev/ttyAMA0,57600` (an absolute path; the baud rate in bit/s, 1200 - 12,000,000).
  The baud rate is required: a wrong default is the commonest reason a serial link is silent.
"""

from __future__ import annotations

from autonomy.errors import UserError

URL_SCHEMES = ("udpin", "udpout", "udp", "tcp", "tcpin")
MIN_BAUD, MAX_BAUD = 1200, 12_000_000
FORMS = ", ".join(s + ":HOST:PORT" for s in URL_SCHEMES) + ", or DEVICE,BAUD (/dev/ttyUSB0,921600)"


def serial_device(url: str) -> tuple[str, int] | None:
    """(device, baud) for a serial URL, None for a network one (not checked: see check_url)."""
    if not url.startswith("/"):
        return None
    device, _, baud = url.rpartition(",")
    if not device or not baud.isdigit():
        return None
    return device, int(baud)


def is_serial(url: str) -> bool:
    return url.startswith("/")


def check_url(url: str) -> None:
    """Raise a UserError unless `url` is one of the forms above."""
    if is_serial(url):
        serial = serial_device(url)
        if serial is None or not MIN_BAUD <= serial[1] <= MAX_BAUD:
            raise UserError(f"bad MAVLink serial URL {url!r}: expected DEVICE,BAUD with an "
                            f"absolute device path and a baud rate of {MIN_BAUD}-{MAX_BAUD}, "
                            f"e.g. /dev/ttyUSB0,921600")
        return
    scheme, sep, rest = url.partition(":")
    host, sep2, port = rest.rpartition(":")
    if not sep or scheme not in URL_SCHEMES or not sep2 or not host or not port.isdigit() \
            or not 0 <= int(port) <= 65535:
        raise UserError(f"bad MAVLink URL {url!r}: expected one of {FORMS}")
