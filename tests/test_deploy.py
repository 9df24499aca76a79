"""deploy/: systemd units (systemd-analyze verify and security), per-UAV environment files,
the production onboard.yaml, and zenoh configurations that take the fleet beyond one machine:
the real services reaching each other through a router, and as peers on distinct addresses
with explicit endpoints (127.0.0.2-4 stand in for three hosts)."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from autonomy.scenario_load import load_scenario

REPO = Path(__file__).resolve().parent.parent
DEPLOY = REPO / "deploy"
UNITS = sorted((DEPLOY / "systemd").glob("*.service"))
SCENARIO = REPO / "config" / "scenarios" / "reference-2uav.yaml"
SYSTEMD_ANALYZE = shutil.which("systemd-analyze")
needs_systemd = pytest.mark.skipif(SYSTEMD_ANALYZE is None,
                                   reason="systemd-analyze not installed (CI installs systemd)")
# systemd-analyze security: 0 = fully locked down ... 10 = fully exposed; "OK" is below 4.
MAX_EXPOSURE = {"sunpatrol-onboard@.service": 2.5, "sunpatrol-vehicle@.service": 2.5,
                "sunpatrol-targets.service": 2.5, "sunpatrol-router.service": 2.5}


def rendered_units(tmp_path: Path) -> list[Path]:
    """The units as installed with this environment's `sunpatrol` (verify checks ExecStart)."""
    exe = Path(sys.executable).parent / "sunpatrol"
    assert exe.exists(), "the package's console script is not installed next to python"
    out = []
    for unit in UNITS:
        text = unit.read_text().replace("/opt/sunpatrol/venv/bin/sunpatrol", str(exe))
        path = tmp_path / unit.name
        path.write_text(text)
        out.append(path)
    return out


def unit_settings(path: Path) -> dict[str, list[str]]:
    settings: dict[str, list[str]] = {}
    for line in path.read_text().splitlines():
        line = line.strip()
        if not line or line.startswith(("#", "[")):
            continue
        key, _, value = line.partition("=")
        settings.setdefault(key, []).append(value)
    return settings


def test_there_are_the_four_units():
    assert [u.name for u in UNITS] == ["sunpatrol-onboard@.service", "sunpatrol-router.service",
                                       "sunpatrol-targets.service", "sunpatrol-vehicle@.service"]


@needs_systemd
def test_units_pass_systemd_analyze_verify(tmp_path):
    for unit in rendered_units(tmp_path):
        p = subprocess.run([SYSTEMD_ANALYZE, "verify", "--man=no", str(unit)],
                           capture_output=True, text=True, timeout=60)
        assert p.returncode == 0 and p.stderr.strip() == "", f"{unit.name}: {p.stderr}"


@needs_systemd
def test_units_security_exposure(tmp_path):
    for unit in rendered_units(tmp_path):
        p = subprocess.run([SYSTEMD_ANALYZE, "security", "--offline=true", "--no-pager",
                            str(unit)], capture_output=True, text=True, timeout=60)
        m = re.search(r"Overall exposure level for \S+: (\d+\.\d+)", p.stdout)
        assert m, p.stdout[-500:] + p.stderr
        score = float(m.group(1))
        print(f"systemd-analyze security --offline=true {unit.name}: {score}")
        assert score <= MAX_EXPOSURE[unit.name], f"{unit.name}: exposure {score}"


def test_onboard_unit_is_a_supervised_hardened_notify_service():
    s = unit_settings(DEPLOY / "systemd" / "sunpatrol-onboard@.service")
    assert s["Type"] == ["notify"] and s["Restart"] == ["on-failure"]
    assert s["WatchdogSec"] and s["DynamicUser"] == ["yes"] and s["ProtectSystem"] == ["strict"]
    assert s["NoNewPrivileges"] == ["yes"] and s["StateDirectory"] == ["sunpatrol/uav-%i"]
    assert "--uav-id %i" in s["ExecStart"][0]


def _env(path: Path) -> dict[str, str]:
    out = {}
    for line in path.read_text().splitlines():
        if line.strip() and not line.lstrip().startswith("#"):
            key, sep, value = line.partition("=")
            assert sep and re.fullmatch(r"[A-Z_][A-Z0-9_]*", key), f"{path.name}: {line!r}"
            out[key] = value
    return out


def test_every_variable_a_unit_uses_is_in_its_environment_files():
    pairs = {"sunpatrol-onboard@.service": sorted((DEPLOY / "env").glob("uav-*.env")),
             "sunpatrol-vehicle@.service": sorted((DEPLOY / "env").glob("vehicle-*.env")),
             "sunpatrol-targets.service": [DEPLOY / "env" / "targets.env"]}
    for unit, envs in pairs.items():
        exec_start = unit_settings(DEPLOY / "systemd" / unit)["ExecStart"][0]
        used = set(re.findall(r"\$\{(\w+)\}", exec_start))
        assert used and envs
        for env in envs:
            assert used <= set(_env(env)), f"{env.name} lacks {used - set(_env(env))}"


def test_the_deploy_onboard_yaml_is_a_valid_service_config(tmp_path):
    from autonomy.onboard.config import load_config
    etc = tmp_path / "etc-sunpatrol"
    etc.mkdir()
    shutil.copy(DEPLOY / "onboard.yaml", etc / "onboard.yaml")
    shutil.copy(SCENARIO, etc / "scenario.yaml")
    shutil.copy(DEPLOY / "zenoh" / "fleet-peer.json5", etc / "zenoh.json5")
    env = _env(DEPLOY / "env" / "uav-1.env")
    config = load_config(etc / "onboard.yaml", uav_id=1, mavlink_url=env["SUNPATROL_MAVLINK"])
    assert config.uav_id == 1 and config.scenario.name == "reference-2uav"
    assert config.zenoh.config_file == etc / "zenoh.json5"


def test_deploy_zenoh_configs_are_valid():
    import zenoh
    modes = {}
    for f in sorted((DEPLOY / "zenoh").glob("*.json5")):
        config = zenoh.Config.from_file(str(f))
        modes[f.stem] = config.get_json("mode").strip('"')
        assert config.get_json("scouting/multicast/enabled") == "false", f.name
    assert modes == {"fleet-peer": "peer", "router": "router", "router-client": "client",
                     "sitl-peer": "peer", "fleet-peer-mtls": "peer", "router-mtls": "router",
                     "router-client-mtls": "client", "router-usrpwd": "router",
                     "router-client-usrpwd": "client"}


def _zenoh_json(config, path: str):
    import json
    return json.loads(config.get_json(path))


def _without_nulls(value):
    if isinstance(value, dict):
        return {k: _without_nulls(v) for k, v in value.items() if v is not None}
    if isinstance(value, list):
        return [_without_nulls(v) for v in value]
    return value


def _make_acl():
    import importlib.util
    spec = importlib.util.spec_from_file_location("make_acl", DEPLOY / "zenoh" / "make-acl.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_secured_zenoh_configs_use_tls_only_and_deny_by_default():
    """The security variants cannot fall back to plain TCP, and their access control (where
    there is one) is exactly what make-acl.py writes for UAVs 0-3, so regenerating it for
    another fleet gives the same rules (tests/test_zenoh_security.py runs these files)."""
    import zenoh
    make_acl = _make_acl()
    acl_by = {"fleet-peer-mtls": "cert", "router-mtls": "cert", "router-usrpwd": "user"}
    for f in sorted((DEPLOY / "zenoh").glob("*-mtls.json5")) + sorted(
            (DEPLOY / "zenoh").glob("*-usrpwd.json5")):
        config = zenoh.Config.from_file(str(f))
        assert _zenoh_json(config, "transport/link/protocols") == ["tls"], f.name
        # An endpoint list not set in the file is zenoh's per-mode default (a mapping).
        endpoints = [e for part in ("listen", "connect")
                     for e in _zenoh_json(config, f"{part}/endpoints")
                     if isinstance(_zenoh_json(config, f"{part}/endpoints"), list)]
        assert endpoints and all(e.startswith("tls/") for e in endpoints), f.name
        acl = _without_nulls(_zenoh_json(config, "access_control"))
        if f.stem in acl_by:
            assert acl == make_acl.acl([0, 1, 2, 3], by=acl_by[f.stem], targets="targets",
                                       observers=["gcs", "recorder"]), f.name
        else:
            assert acl.get("enabled") is False, f.name


def test_make_acl_gives_one_rule_per_uav_and_refuses_bad_ids():
    make_acl = _make_acl()
    assert make_acl.parse_ids("0-2,7") == [0, 1, 2, 7]
    block = make_acl.acl([3, 9], by="user", targets="targets", observers=["gcs"])
    speaks = {r["id"]: r["key_exprs"] for r in block["rules"] if r["id"].startswith("uav-")}
    assert speaks == {"uav-3-speaks": ["sunpatrol/*/uav/3/**", "sunpatrol/*/alive/uav/3"],
                      "uav-9-speaks": ["sunpatrol/*/uav/9/**", "sunpatrol/*/alive/uav/9"]}
    assert {"id": "uav-9", "usernames": ["uav-9"]} in block["subjects"]
    for bad in ("x", "3-1", "1,-2", ""):
        p = subprocess.run([sys.executable, str(DEPLOY / "zenoh" / "make-acl.py"), "--uavs",
                            bad], capture_output=True, text=True, timeout=30)
        assert p.returncode == 2 and p.stdout == "", bad
        assert len(p.stderr.splitlines()) == 1 and "Traceback" not in p.stderr, p.stderr


@pytest.mark.skipif(shutil.which("openssl") is None, reason="make-certs.sh needs openssl")
def test_make_certs_sh_makes_a_fleet_ca_and_host_certificates_zenoh_accepts(tmp_path):
    """The user-facing tool: its certificates carry two mTLS peers (fleet-peer-mtls.json5,
    ACL on), its keys are owner-only, and it never overwrites a key."""
    import json
    import zenoh
    tool = DEPLOY / "zenoh" / "make-certs.sh"
    pki = tmp_path / "pki"

    def run(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run(["sh", str(tool), str(pki), *args], capture_output=True,
                              text=True, timeout=60)
    assert run("ca").returncode == 0
    for name in ("uav-1", "gcs"):
        assert run("host", name, "127.0.0.1", "localhost").returncode == 0
        for f, mode in (("host.key", 0o600), ("host.pem", 0o644), ("ca.pem", 0o644)):
            assert (pki / name / f).stat().st_mode & 0o777 == mode, f"{name}/{f}"
    again = run("host", "uav-1", "127.0.0.1")
    assert again.returncode == 2 and "not overwriting" in again.stderr
    assert run("ca").returncode == 2

    def session(name: str, listen: list[str], connect: list[str]) -> zenoh.Session:
        text = (DEPLOY / "zenoh" / "fleet-peer-mtls.json5").read_text().replace(
            "/run/credentials/sunpatrol-onboard@1.service/zenoh-", f"{pki / name}/")
        path = tmp_path / f"{name}.json5"
        path.write_text(text)
        config = zenoh.Config.from_file(str(path))
        config.insert_json5("listen/endpoints", json.dumps(listen))
        config.insert_json5("connect/endpoints", json.dumps(connect))
        return zenoh.open(config)
    ep = f"tls/127.0.0.1:{_free_port('127.0.0.1')}"
    got: list[str] = []
    gcs = session("gcs", [ep], [])
    uav = session("uav-1", [], [ep])
    try:
        sub = gcs.declare_subscriber("sunpatrol/**", lambda s: got.append(str(s.key_expr)))
        deadline = time.monotonic() + 10.0
        while not got and time.monotonic() < deadline:
            uav.put("sunpatrol/f/uav/1/state", b"{}")
            time.sleep(0.1)
        assert got and set(got) == {"sunpatrol/f/uav/1/state"}
        sub.undeclare()
    finally:
        uav.close()
        gcs.close()


@needs_systemd
def test_zenoh_tls_drop_in_verifies_with_the_onboard_unit(tmp_path):
    unit = rendered_units(tmp_path)[0]
    assert unit.name == "sunpatrol-onboard@.service"
    drop_in = tmp_path / "sunpatrol-onboard@.service.d"
    drop_in.mkdir()
    shutil.copy(DEPLOY / "zenoh" / "zenoh-tls.conf", drop_in / "zenoh-tls.conf")
    p = subprocess.run([SYSTEMD_ANALYZE, "verify", "--man=no", str(unit)],
                       capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert p.returncode == 0 and p.stderr.strip() == "", p.stderr
    settings = unit_settings(DEPLOY / "zenoh" / "zenoh-tls.conf")
    assert sorted(v.split(":")[0] for v in settings["LoadCredential"]) == [
        "zenoh-ca.pem", "zenoh-host.key", "zenoh-host.pem"]


# ------------------------------------------------------------------ beyond one machine

def _free_port(host: str) -> int:
    import socket
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


class Fleet:
    """Real processes of one UAV's worth of fleet: target emulator, vehicle emulator, onboard
    service, each with its own zenoh endpoints; started on a shared clock a few s ahead."""

    def __init__(self, tmp_path: Path, fleet: str):
        self.tmp = tmp_path
        self.fleet = fleet
        self.procs: list[subprocess.Popen] = []
        self.epoch = time.time() + 4.0
        self.speedup = 5.0
        self.clock = ["--epoch", repr(self.epoch), "--speedup", repr(self.speedup)]

    def start(self, name: str, argv: list[str]) -> subprocess.Popen:
        log = open(self.tmp / f"{name}.log", "wb")
        p = subprocess.Popen([sys.executable, "-m", "fleet.cli", *argv], stdout=log,
                             stderr=subprocess.STDOUT, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        log.close()
        self.procs.append(p)
        return p

    def targets(self, zenoh_config: Path, *endpoints: str) -> None:
        self.start("targets", ["targets", "--scenario", str(SCENARIO), "--zenoh-config",
                               str(zenoh_config), "--fleet", self.fleet, *endpoints, *self.clock])

    def uav(self, zenoh_config: Path, *endpoints: str) -> None:
        port = _free_port("127.0.0.1")
        self.start("vehicle", ["vehicle", "--id", "0", "--scenario", str(SCENARIO), "--mavlink",
                               f"udpin:127.0.0.1:{port}", *self.clock])
        cfg = self.tmp / "onboard.yaml"
        cfg.write_text(yaml.safe_dump({"scenario": str(SCENARIO), "zenoh": {
            "config": str(zenoh_config), "fleet": self.fleet}, "state_dir": str(self.tmp / "st")}))
        self.start("onboard", ["onboard", "--config", str(cfg), "--uav-id", "0", "--mavlink",
                               f"udpout:127.0.0.1:{port}", *endpoints, *self.clock])

    def now(self) -> float:
        return (time.time() - self.epoch) * self.speedup

    def stop(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.terminate()
        for p in self.procs:
            try:
                p.wait(timeout=15)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()

    def logs(self) -> str:
        return "\n".join(f"--- {f.name}\n{f.read_text(errors='replace')[-1500:]}"
                         for f in sorted(self.tmp.glob("*.log")))


def _observe(fleet: Fleet, zenoh_config: Path, listen, connect) -> None:
    """An observer on its own endpoints sees every target and UAV 0 (alive, flying)."""
    from fleet.bus import BusConfig, FleetBus, ObserverRole
    n_targets = len(load_scenario(SCENARIO).targets)
    config = BusConfig(zenoh_config, fleet=fleet.fleet, listen=listen, connect=connect)
    with FleetBus(config, ObserverRole(), now_s=fleet.now) as bus:
        deadline = time.monotonic() + 45.0
        while time.monotonic() < deadline:
            states = bus.uav_states()
            if len(bus.target_states()) == n_targets and 0 in bus.alive_uavs() and \
                    0 in states and states[0].t_s > 0.0:
                break
            time.sleep(0.1)
        else:
            raise AssertionError("observer did not hear the fleet:\n" + fleet.logs())
        assert sum(bus.rejections().values()) == 0


@pytest.mark.slow
def test_services_reach_each_other_through_a_zenoh_router(tmp_path):
    port = _free_port("127.0.0.1")
    router_ep = f"tcp/127.0.0.1:{port}"
    client = DEPLOY / "zenoh" / "router-client.json5"
    from zenoh_secure import router as start_router
    router = start_router(DEPLOY / "zenoh" / "router.json5", router_ep)   # sunpatrol router
    fleet = Fleet(tmp_path, "routed")
    try:
        fleet.targets(client, "--connect", router_ep)
        fleet.uav(client, "--connect", router_ep)
        _observe(fleet, client, None, (router_ep,))
    finally:
        fleet.stop()
        router.stop()


@pytest.mark.slow
def test_services_as_peers_on_distinct_hosts_with_explicit_endpoints(tmp_path):
    """Three 'hosts' (127.0.0.2, .3, .4), each listening on its own address, connected in a
    chain (UAV -> targets -> observer): no shared port, no multicast, gossip does the rest."""
    peer = DEPLOY / "zenoh" / "fleet-peer.json5"
    targets_ep = f"tcp/127.0.0.2:{_free_port('127.0.0.2')}"
    observer_ep = f"tcp/127.0.0.3:{_free_port('127.0.0.3')}"
    uav_ep = f"tcp/127.0.0.4:{_free_port('127.0.0.4')}"
    fleet = Fleet(tmp_path, "hosts")
    try:
        fleet.targets(peer, "--listen", targets_ep, "--connect", observer_ep)
        fleet.uav(peer, "--listen", uav_ep, "--connect", targets_ep)
        _observe(fleet, peer, (observer_ep,), ())
    finally:
        fleet.stop()
