"""The onboard service while it cannot start (issue 19): in every waiting state it says what
it waits for and why within 10 s (log line and systemd STATUS=), never sends READY=1, and
SIGTERM ends it within 5 s. Real processes: `sunpatrol onboard`, `sunpatrol router`
(zenoh's router mode) on loopback with TLS and user/password from the shipped deploy files,
multicast scouting off; certificates made per test."""

from __future__ import annotations

import signal
import time
from pathlib import Path

import pytest
import yaml

from onboard_helpers import SCENARIO, SUNPATROL, Proc, free_tcp_port, free_udp_port
from test_onboard_sitl import NotifyListener
from zenoh_pki import FleetCa
from zenoh_secure import DEPLOY_ZENOH, render, router, tls_endpoint

REPORT_WITHIN_S = 10.0
EXIT_WITHIN_S = 5.0


def _onboard(tmp_path: Path, zenoh_file: Path, connect: str, notify: NotifyListener) -> Proc:
    config = tmp_path / "onboard.yaml"
    config.write_text(yaml.safe_dump({"scenario": str(SCENARIO),
                                      "zenoh": {"config": str(zenoh_file)}}))
    return Proc(SUNPATROL + ["onboard", "--config", str(config), "--uav-id", "0",
                             "--mavlink", f"udpin:127.0.0.1:{free_udp_port()}",
                             "--connect", connect],
                env={"STATE_DIRECTORY": str(tmp_path / "state"),
                     "NOTIFY_SOCKET": str(notify.path)}, name="onboard")


def _waits_then_exits_on_sigterm(service: Proc, notify: NotifyListener, event: str,
                                 reason: str) -> dict[str, str]:
    """The service's first `event` line comes within REPORT_WITHIN_S of its start and gives
    `reason`; STATUS= says the same; no READY=1; SIGTERM -> exit 0 within EXIT_WITHIN_S."""
    started = time.monotonic()
    try:
        line = service.wait_event(event, REPORT_WITHIN_S + 5.0)
        assert line["_at"] - started <= REPORT_WITHIN_S, line
        assert reason in line["reason"], line
        time.sleep(0.3)
        assert any(f"STATUS=waiting for the" in m and reason in m for m in notify.messages), \
            notify.messages
        assert not any("READY=1" in m for m in notify.messages)
        sent = time.monotonic()
        service.signal(signal.SIGTERM)
        assert service.wait(EXIT_WITHIN_S + 5.0) == 0, service.lines[-10:]
        took = time.monotonic() - sent
        print(f"{event}: {line['_line']}: {service.lines[line['_line']]}\n"
              f"SIGTERM -> exit {took:.2f} s")
        assert took <= EXIT_WITHIN_S, took
    finally:
        service.stop()
        notify.close()
    assert service.events("exit")[-1]["why"].startswith("signal")
    assert "Traceback" not in "\n".join(service.lines)
    assert not any("READY=1" in m for m in notify.messages)
    assert any("STOPPING=1" in m for m in notify.messages)
    return line


def test_tls_router_with_a_certificate_from_another_ca(tmp_path):
    """(a) The tester's case: router-client-mtls.json5 with this host's CA and certificate
    from another CA than the router's. zenoh retries for ever inside zenoh.open."""
    pki, other = FleetCa(tmp_path / "pki"), FleetCa(tmp_path / "other", "another CA")
    ep = tls_endpoint()
    zenohd = router(render("router-mtls.json5", pki.issue("router").directory,
                           tmp_path / "router.json5"), ep)
    notify = NotifyListener(tmp_path)
    client = render("router-client-mtls.json5", other.issue("uav-0").directory,
                    tmp_path / "client.json5")
    try:
        _waits_then_exits_on_sigterm(_onboard(tmp_path, client, ep, notify), notify,
                                     "waiting_for_fleet_bus",
                                     "router's certificate is not trusted")
        # The router saw the refused handshakes and logged them as warnings.
        time.sleep(0.2)
        assert "event=tls_refused" in zenohd.stderr(tail=None), zenohd.stderr()
    finally:
        zenohd.stop()


def test_unreachable_router_endpoint(tmp_path):
    """(b) A client whose router endpoint is a free port nobody listens on."""
    notify = NotifyListener(tmp_path)
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    _waits_then_exits_on_sigterm(_onboard(tmp_path, DEPLOY_ZENOH / "router-client.json5", ep,
                                          notify), notify, "waiting_for_fleet_bus",
                                 "connection refused")


def test_wrong_password_against_a_usrpwd_router(tmp_path):
    """(c) router-usrpwd.json5 / router-client-usrpwd.json5 with a wrong password: the TLS
    handshake succeeds, zenoh refuses the session. The router logs the refused login with
    the client's address."""
    pki = FleetCa(tmp_path / "pki")
    ep = tls_endpoint()
    host = pki.issue("router")
    (host.directory / "users.txt").write_text("uav-0:pw-of-uav-0\n")
    (host.directory / "users.txt").chmod(0o600)
    zenohd = router(render("router-usrpwd.json5", host.directory, tmp_path / "router.json5"),
                    ep)
    notify = NotifyListener(tmp_path)
    client = render("router-client-usrpwd.json5", pki.issue("client").directory,
                    tmp_path / "client.json5", user="uav-0", password="guessed")
    try:
        _waits_then_exits_on_sigterm(_onboard(tmp_path, client, ep, notify), notify,
                                     "waiting_for_fleet_bus", "user/password refused")
        text = zenohd.stderr(tail=None)
        refused = [x for x in text.splitlines() if "event=login_refused" in x]
        assert refused and "level=warning" in refused[0] and "peer=127.0.0.1:" in refused[0], \
            text[-2000:]
        assert "Invalid password" in refused[0]
    finally:
        zenohd.stop()


def test_no_autopilot_answering(tmp_path):
    """(d) The bus is up (a router, the service its client), the MAVLink udpin port hears
    nothing: `waiting_for_autopilot`, no READY=1, SIGTERM exits."""
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    zenohd = router(DEPLOY_ZENOH / "router.json5", ep)
    notify = NotifyListener(tmp_path)
    try:
        service = _onboard(tmp_path, DEPLOY_ZENOH / "router-client.json5", ep, notify)
        service.wait_event("bus_open", 30)
        _waits_then_exits_on_sigterm(service, notify, "waiting_for_autopilot",
                                     "nothing received")
    finally:
        zenohd.stop()


def test_router_command_is_ready_routes_and_exits_on_sigterm(tmp_path):
    """`sunpatrol router`: READY=1 on the notify socket once open, two clients talk through
    it (they are not peers of each other), SIGTERM ends it with STOPPING=1 within 5 s."""
    import zenoh
    from zenoh_secure import raw_session
    notify = NotifyListener(tmp_path)
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    proc = Proc(SUNPATROL + ["router", "--config", str(DEPLOY_ZENOH / "router.json5"),
                             "--listen", ep], env={"NOTIFY_SOCKET": str(notify.path)},
                name="router")
    sessions: list[zenoh.Session] = []
    try:
        proc.wait_event("ready", 20)
        time.sleep(0.2)
        assert any("READY=1" in m and ep.split("/")[1] in m for m in notify.messages), \
            notify.messages
        client = DEPLOY_ZENOH / "router-client.json5"
        sessions += [raw_session(client, connect=(ep,)), raw_session(client, connect=(ep,))]
        got: list[bytes] = []
        sessions[1].declare_subscriber("sunpatrol/test/**",
                                       lambda s: got.append(s.payload.to_bytes()))
        deadline = time.monotonic() + 10.0
        while not got and time.monotonic() < deadline:
            sessions[0].put("sunpatrol/test/hello", b"through the router")
            time.sleep(0.1)
        assert got and got[0] == b"through the router"
        sent = time.monotonic()
        proc.signal(signal.SIGTERM)
        assert proc.wait(10) == 0
        assert time.monotonic() - sent <= EXIT_WITHIN_S
        time.sleep(0.2)
    finally:
        for s in sessions:
            s.close()
        proc.stop()
        notify.close()
    assert any("STOPPING=1" in m for m in notify.messages)
    assert proc.events("link_accepted") == []        # plain tcp: no TLS accept lines
    assert proc.events("exit")[-1]["why"] == "signal"


@pytest.mark.parametrize("argv,expect", [
    (["--config", "no-such.json5"], "zenoh config file not found"),
    (["--config", str(DEPLOY_ZENOH / "router-client.json5")], 'mode must be "router"'),
])
def test_router_bad_input_is_one_line_exit_2(argv, expect):
    import subprocess
    p = subprocess.run(SUNPATROL + ["router", *argv], capture_output=True, text=True,
                       timeout=60)
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and expect in p.stderr, p.stderr
