"""MAVLink connection URLs: the one check shared with the onboard service
(autonomy.mavlink_url: UDP, TCP and serial DEVICE,BAUD)."""

from autonomy.mavlink_url import URL_SCHEMES, check_url, is_serial, serial_device

__all__ = ["URL_SCHEMES", "check_url", "is_serial", "serial_device"]
