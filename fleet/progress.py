"""What `sunpatrol sim` shows: a live status line while the fleet flies (from the recorder's
STATUS notifications) and the result table at the end.

On a terminal the line is redrawn in place; otherwise (a log, CI) one line is printed per 10 %
of the mission so logs stay short.
"""

from __future__ import annotations

import math
from typing import Sequence, TextIO

from autonomy.flight_phase import AT_ALTITUDE_TOLERANCE_M
from autonomy.scenario import Scenario


def status_line(status: dict) -> str:
    t, T = status.get("t_s", 0.0), status.get("duration_s", 0.0)
    battery = " ".join(f"U{u}:{b:.0f}%" for u, b in zip(status.get("uavs", ()),
                                                         status.get("battery_pct", ())))
    ready = (f"  services ready {status['services_ready']}/{status['services']}"
             if "services" in status and status["services_ready"] < status["services"] else "")
    return (f"t={t:5.0f}/{T:.0f} s  visits {status.get('visits', 0):3d}  max revisit "
            f"{status.get('max_revisit_s', 0.0):5.0f} s  battery {battery}{ready}")


class FleetProgress:
    def __init__(self, scenario: Scenario, stream: TextIO):
        self.stream = stream
        self.duration_s = scenario.duration_s
        self.tty = bool(getattr(stream, "isatty", lambda: False)())
        self._shown_bucket = -1
        self._last = ""
        self._drawn = False

    def update(self, status: dict) -> None:
        line = status_line(status)
        if line == self._last:
            return
        self._last = line
        if self.tty:
            self.stream.write(f"\rsim {line}\033[K")
            self._drawn = True
        else:
            fraction = status.get("t_s", 0.0) / self.duration_s if self.duration_s else 1.0
            bucket = int(math.floor(max(0.0, min(1.0, fraction)) * 10))
            if bucket <= self._shown_bucket:
                return
            self._shown_bucket = bucket
            self.stream.write(f"sim {line}\n")
        self.stream.flush()

    def close(self) -> None:
        if self.tty and self._drawn:
            self.stream.write("\n")
            self.stream.flush()


def _fmt(value, spec: str = ".1f", none: str = "-") -> str:
    if value is None:
        return none
    return format(value, spec)


def result_table(scenario: Scenario, report: dict | None, processes: Sequence[dict],
                 wall_s: float) -> str:
    """The end-of-run summary: mission figures, per UAV, per target, per process."""
    lines = []
    if report is None:
        lines.append(f"{scenario.name}: no report (the run did not finish); "
                     f"{wall_s:.1f} s wall")
    else:
        sitl = report.get("sitl", {})
        speed = scenario.duration_s / wall_s if wall_s > 0 else math.inf
        lines.append(f"{scenario.name}: seed {report['seed']}, SITL x{sitl.get('speedup', '?')}"
                     f" ({speed:.1f}x real time over {wall_s:.1f} s wall, all processes): max "
                     f"revisit {report['max_revisit_s']:.1f} s, mean "
                     f"{report['mean_revisit_s']:.1f} s, collisions {report['collisions']}")
        # Shadow and clearance split by phase (autonomy.flight_phase): a take-off from a
        # shadowed street is not flight in shadow at z, and must not read as a broken rule.
        lines.append(f"{'UAV':>4} {'dist m':>8} {'used Wh':>8} {'harv Wh':>8} {'min Wh':>7} "
                     f"{'final Wh':>8} {'shadow@z s':>10} {'shadow tr s':>11} "
                     f"{'clear@z m':>9} {'clear tr m':>10} {'min sep m':>9}")
        for u in report["uavs"]:
            lines.append(f"{u['id']:>4} {u['distance_m']:8.0f} {u['energy_used_j'] / 3600:8.2f} "
                         f"{u['energy_harvested_j'] / 3600:8.2f} "
                         f"{u['min_battery_j'] / 3600:7.2f} {u['final_energy_j'] / 3600:8.2f} "
                         f"{u['shadow_time_at_z_s']:10.1f} {u['shadow_time_transit_s']:11.1f} "
                         f"{_fmt(u['min_clearance_at_z_m'], '.1f'):>9} "
                         f"{_fmt(u['min_clearance_transit_m'], '.1f'):>10} "
                         f"{_fmt(u['min_separation_m'], '.0f'):>9}")
        lines.append(f"  @z: |up - z| <= {AT_ALTITUDE_TOLERANCE_M:g} m, z = "
                     f"{scenario.altitude_m:g} m (the mission); tr: transit (ground, take-off, "
                     f"descent, RTL)")
        lines.append("  clear: min horizontal distance to a wall of a building at least as tall "
                     "as the UAV (< 0: inside; -: none)")
        lines.append(f"{'tgt':>4} {'visits':>6} {'revisit s':>9} {'gap w/ ends s':>13}")
        for t in report["targets"]:
            lines.append(f"{t['id']:>4} {t['visits']:6d} {t['revisit_s']:9.1f} "
                         f"{t['max_gap_with_ends_s']:13.1f}")
        gaps = sitl.get("setpoint_gaps") or {}
        if gaps:
            worst = max((g["gap_p99_s"] or 0.0) for g in gaps.values())
            longest = max((g["gap_max_s"] or 0.0) for g in gaps.values())
            lines.append(f"setpoint gaps (sim s): p99 {worst:.2f}, max {longest:.2f}")
        for rule in sitl.get("safety", []):
            lines.append(f"SAFETY: {rule}")
        lines += faults_block(report.get("supervision"))
    if processes:
        lines.append(f"{'process':<14} {'rc':>4} {'ended t s':>9} {'CPU s':>7} {'RSS MB':>7} "
                     f"{'lag s':>6} {'restarts':>8}")
        for p in processes:
            ended = "stopped" if p.get("stopped_by_launcher") else _fmt(p.get("ended_sim_s"), ".1f")
            lines.append(f"{p['name']:<14} {_fmt(p['returncode'], 'd'):>4} {ended:>9} "
                         f"{p['cpu_s']:7.2f} {p['max_rss_mb']:7.1f} "
                         f"{_fmt(p['vehicle_max_lag_s'], '.2f'):>6} {p.get('restarts', 0):8d}")
    return "\n".join(lines)


def faults_block(sup: dict | None) -> list[str]:
    """The faults of the run (report.json `supervision`): one line each, and the visit check."""
    if not sup or not (sup.get("faults") or sup.get("chaos")):
        return []
    chaos = sup.get("chaos")
    head = f"faults ({'chaos seed ' + str(chaos['seed']) if chaos else 'no --chaos'}): "
    faults = sup.get("faults", [])
    restarts = sum(sup.get("restarts", {}).values())
    lines = [head + f"{len(faults)}, restarts {restarts}"
             + (f", given up: {', '.join(sup['gave_up'])}" if sup.get("gave_up") else "")]
    lines.append(f"{'t s':>7} {'child':<11} {'fault':<11} {'status':<18} {'down s':>7} "
                 f"{'restart':>7}")
    for f in faults:
        down = "-" if f["down_sim_s"] is None else f"{f['down_sim_s']:.1f}"
        restart = "gave up" if f["gave_up"] else ("-" if f["restart"] is None else str(f["restart"]))
        lines.append(f"{f['t_sim_s']:7.1f} {f['child']:<11} {f['cause']:<11} {f['status']:<18} "
                     f"{down:>7} {restart:>7}")
    v = sup.get("visits")
    if v:
        lines.append(f"visits committed {v['visits_committed']}, reported "
                     f"{v['visits_reported']}: lost {v['lost']}, duplicated {v['duplicated']}")
    return lines
