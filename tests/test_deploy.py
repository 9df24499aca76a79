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
ROUTER = Path(__file__).resolve().parent / "zenoh_router.py"
SYSTEMD_ANALYZE = shutil.which("systemd-analyze")
needs_systemd = pytest.mark.skipif(SYSTEMD_ANALYZE is None,
                                   reason="systemd-analyze not installed (CI installs systemd)")
# systemd-analyze security: 0 = fully locked down ... 10 = fully exposed; "OK" is below 4.
MAX_EXPOSURE = {"sunpatrol-onboard@.service": 2.5, "sunpatrol-vehicle@.service": 2.5,
                "sunpatrol-targets.service": 2.5}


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


def test_there_are_the_three_units():
    assert [u.name for u in UNITS] == ["sunpatrol-onboard@.service", "sunpatrol-targets.service",
                                       "sunpatrol-vehicle@.service"]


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
                     "sitl-peer": "peer"}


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
    router = subprocess.Popen([sys.executable, str(ROUTER), str(DEPLOY / "zenoh" / "router.json5"),
                               router_ep], stdout=subprocess.PIPE, text=True)
    fleet = Fleet(tmp_path, "routed")
    try:
        assert router.stdout.readline().strip() == "READY"
        fleet.targets(client, "--connect", router_ep)
        fleet.uav(client, "--connect", router_ep)
        _observe(fleet, client, None, (router_ep,))
    finally:
        fleet.stop()
        router.terminate()
        router.wait(timeout=15)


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
