"""Serial MAVLink links (`DEVICE,BAUD`, autonomy/mavlink_url.py): the onboard session talks to
a real `sunpatrol vehicle` process over two pseudo-terminals joined by a byte relay made here,
as a companion computer talks to its autopilot over a UART."""

from __future__ import annotations

import os
import select
import subprocess
import threading
import time
import tty

import pytest

from autonomy.errors import UserError
from autonomy.mavlink_url import check_url, serial_device
from autonomy.onboard.log import EventLog, Level
from autonomy.onboard.mavlink_link import FlightMode, Result
from autonomy.onboard.notify import Notifier
from autonomy.onboard.config import load_config
from autonomy.onboard.session import Session, SessionHooks, open_link
from onboard_helpers import SCENARIO, SUNPATROL, Run

BAUD = 921600


class PtyRelay:
    """Two pty pairs; whatever is written to one slave comes out of the other (a null-modem
    cable). The slaves are the two ends' serial devices."""

    def __init__(self):
        self.masters, self.devices = [], []
        for _ in range(2):
            master, slave = os.openpty()
            tty.setraw(slave)          # no echo, no line discipline: bytes as they are
            self.masters.append(master)
            self.devices.append((os.ttyname(slave), slave))
        self.bytes = [0, 0]
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        a, b = self.masters
        while not self._stop.is_set():
            ready = select.select([a, b], [], [], 0.05)[0]
            for src in ready:
                try:
                    data = os.read(src, 4096)
                except OSError:         # EIO while the other side has no one on its slave
                    continue
                dst = b if src == a else a
                self.bytes[src == b] += len(data)
                os.write(dst, data)

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        for fd in self.masters + [fd for _, fd in self.devices]:
            os.close(fd)


def test_serial_urls_are_checked():
    assert serial_device("/dev/ttyUSB0,921600") == ("/dev/ttyUSB0", 921600)
    assert serial_device("udpin:127.0.0.1:14550") is None
    check_url("/dev/ttyAMA0,57600")
    for bad in ("/dev/ttyUSB0", "/dev/ttyUSB0,fast", "/dev/ttyUSB0,12", "ttyUSB0,57600",
                "serial:/dev/ttyUSB0:57600"):
        with pytest.raises(UserError):
            check_url(bad)


def test_vehicle_refuses_a_missing_serial_device_in_one_line(tmp_path):
    r = subprocess.run(SUNPATROL + ["vehicle", "--id", "0", "--scenario", str(SCENARIO),
                                    "--mavlink", f"{tmp_path}/no-such-tty,{BAUD}",
                                    "--duration", "1"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "cannot open MAVLink link" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr


def test_onboard_session_over_a_serial_pty_pair(tmp_path):
    relay = PtyRelay()
    run = Run.new(tmp_path, speedup=8.0, start_in_s=1.5)
    (vehicle_tty, _), (onboard_tty, _) = relay.devices
    vehicle = subprocess.Popen(
        SUNPATROL + ["vehicle", "--id", "1", "--scenario", str(SCENARIO),
                     "--mavlink", f"{vehicle_tty},{BAUD}", *run.clock_args()],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    config = load_config(run.config("onboard.yaml"), uav_id=1,
                         mavlink_url=f"{onboard_tty},{BAUD}", speedup=run.speedup,
                         epoch_unix_s=run.epoch)
    link = open_link(config, tmp_path)
    session = Session(config, link, now_s=run.sim_now_s, wall_s=time.monotonic,
                      log=EventLog(Level.ERROR), notifier=Notifier(environ={}),
                      stop=threading.Event(), hooks=SessionHooks())
    try:
        session.connect()
        assert session.heartbeat is not None and session.heartbeat.sysid == 2
        kw = session._cmd_kw()
        assert link.set_mode(FlightMode.GUIDED, **kw) is Result.ACCEPTED
        assert link.arm(**kw) is Result.ACCEPTED
        assert link.set_mode(FlightMode.LOITER, **kw) is Result.ACCEPTED
        assert relay.bytes[0] > 0 and relay.bytes[1] > 0      # both ways over the ptys
    finally:
        link.close()
        vehicle.terminate()
        _, stderr = vehicle.communicate(timeout=10)
        relay.close()
    assert "Traceback" not in stderr and f"{vehicle_tty},{BAUD}" in stderr, stderr
