"""The UAV as a member of its fleet (docs/onboard.md, "Fleet"): its state and claim on the bus,
the coverage it sees (Definition 1) published as visits, restored visits republished, and
the fleet as the planner sees it (live peers, targets, the ledger's last visits).

The bus is attached for the mission's duration (`attach`) and called from the control loop
(publishing, coverage) and the planner thread (the views); FleetBus keeps its received state
under its own lock, and the views only read it. zenoh's threads call `on_presence`.
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np

from autonomy.choice import partition
from autonomy.navigator import PeerView, TargetView
from autonomy.onboard.config import OnboardConfig
from autonomy.onboard.log import EventLog
from autonomy.onboard.state import (AIRBORNE_M, VISIT_PUBLISH_PERIOD_S, Guidance, Reported,
                                    VehicleStatus)
from autonomy.onboard.store import LoadedState
from autonomy.trajectory import Trajectory
from autonomy.vehicle import VehicleModel
from autonomy.world import World

PEER_EXTRAPOLATE_MAX_S = 5.0


def trajectory_of(target) -> Trajectory:
    """The predicted path of a bus TargetState as a Trajectory."""
    pts = target.trajectory
    return Trajectory(target.target_id, np.array([p.t_s for p in pts], dtype=float),
                      np.array([p.east_m for p in pts], dtype=float),
                      np.array([p.north_m for p in pts], dtype=float))


class FleetParticipant:
    def __init__(self, config: OnboardConfig, world: World, model: VehicleModel,
                 radius_m: float, *, log: EventLog, now_s: Callable[[], float],
                 record_visit: Callable[[int, float, float], None]) -> None:
        self.config = config
        self.uav_id = config.uav_id
        self.world = world
        self.model = model
        self.radius_m = radius_m
        self.log = log
        self.now_s = now_s
        self.record_visit = record_visit    # the state directory's append, before publishing
        self.bus = None
        self._open_visits: dict[int, list[float]] = {}   # target -> [start, end, published]
        # (own targets, live peers) last logged: a peer lost or joined is logged even when the
        # own share did not change (a dead peer that held no target).
        self._partition: tuple[tuple[int, ...], tuple[int, ...]] | None = None
        self._last_state_s = -math.inf
        self._published_claim: int | None = None
        self._trajectories: dict[int, tuple[object, Trajectory]] = {}
        self.visits_recorded = 0
        self.resumed_visits = 0

    def attach(self, bus) -> None:
        self.bus = bus

    def detach(self) -> None:
        self.bus = None

    def on_presence(self, uav_id: int, alive: bool) -> None:
        if uav_id != self.uav_id:
            self.log.info("peer_joined" if alive else "peer_lost", peer=uav_id,
                          t_s=self.now_s())

    def restore(self, loaded: LoadedState, path) -> None:
        """Republish the visits a previous run of this service recorded."""
        from fleet.schema import VisitEvent
        for tid, visits in loaded.visits.items():
            for v in visits:
                self.bus.publish_visit(VisitEvent(self.uav_id, tid, v.start_s, v.end_s))
                self.resumed_visits += 1
        self.log.info("state_loaded", path=str(path), records=loaded.records,
                      skipped=loaded.skipped, visits=self.resumed_visits,
                      last_phase=loaded.last_phase)

    # ------------------------------------------------------------------ publishing
    def publish_state(self, t: float, vehicle: VehicleStatus, guidance: Guidance | None,
                      force: bool = False) -> None:
        """State and claim every state period; a changed claim at once."""
        # Only a flying mission claims: a hold or a lost link must free the target.
        claim = guidance.claim if (guidance is not None and vehicle.mode_name == "mission") \
            else None
        # A changed claim goes out at once: the others must not pick the same target.
        changed = claim != self._published_claim
        if self.bus is None or (not force and not changed and t - self._last_state_s
                                < self.config.mission.state_period_s):
            return
        self._last_state_s = t
        from fleet.schema import Claim, UavMode, UavState
        rep = vehicle.reported
        mode = UavMode(vehicle.mode_name)
        if rep is not None:
            pct = vehicle.battery_pct if vehicle.battery_pct is not None else 100.0
            sunlit = (vehicle.sunlit if vehicle.sunlit is not None else
                      bool(self.world.sunlit_at(rep.east_m, rep.north_m, rep.up_m, t)))
            self.bus.publish_state(UavState(
                self.uav_id, t, rep.east_m, rep.north_m, rep.up_m,
                rep.heading_rad, abs(rep.speed_m_s),
                pct / 100.0 * self.model.battery_capacity_j, pct, mode, sunlit))
        self._published_claim = claim
        self.bus.publish_claim(Claim(self.uav_id, t, claim,
                                     guidance.intercept_t_s if claim is not None else None))
        self._log_partition(t, rep)

    def _log_partition(self, t: float, rep: Reported | None) -> None:
        if rep is None:
            return
        uav_xy = {self.uav_id: (rep.east_m, rep.north_m)}
        uav_xy.update({p.uav_id: (p.east_m, p.north_m) for p in self.peers(t)})
        target_xy = {tv.target_id: (tv.east_m, tv.north_m) for tv in self.targets(t)}
        mine = tuple(partition(uav_xy, target_xy).get(self.uav_id, ()))
        peers = tuple(u for u in sorted(uav_xy) if u != self.uav_id)
        if (mine, peers) != self._partition:
            self._partition = (mine, peers)
            self.log.info("partition", t_s=t, targets=",".join(map(str, mine)) or "-",
                          peers=",".join(map(str, peers)) or "-")

    # ------------------------------------------------------------------ coverage
    def coverage(self, t: float, rep: Reported | None) -> None:
        """Definition 1 from the reported position: within R and camera LoS."""
        if rep is None or self.bus is None or rep.up_m < AIRBORNE_M:
            return
        targets = self.targets(t)
        covered: set[int] = set()
        if targets:
            txy = np.array([[tv.east_m, tv.north_m] for tv in targets])
            uxy = np.array([[rep.east_m, rep.north_m]])
            d = np.hypot(txy[:, 0] - rep.east_m, txy[:, 1] - rep.north_m)
            near = np.flatnonzero(d <= self.radius_m)
            if len(near):
                los = self.world.camera_los(np.repeat(uxy, len(near), axis=0), txy[near])
                covered = {targets[i].target_id for i, ok in zip(near, los) if ok}
        for tid in covered:
            v = self._open_visits.get(tid)
            if v is None:
                self._open_visits[tid] = [t, t, -math.inf]
                self.log.info("visit_start", target=tid, t_s=t)
                v = self._open_visits[tid]
            v[1] = t
            if t - v[2] >= VISIT_PUBLISH_PERIOD_S:
                self._record_visit(tid, v[0], v[1])
                v[2] = t
        for tid in [k for k in self._open_visits if k not in covered]:
            a, b, _ = self._open_visits.pop(tid)
            self._record_visit(tid, a, b)
            self.visits_recorded += 1
            self.log.info("visit", target=tid, start_s=a, end_s=b)

    def _record_visit(self, tid: int, a: float, b: float) -> None:
        from fleet.schema import VisitEvent
        self.record_visit(tid, a, b)
        self.bus.publish_visit(VisitEvent(self.uav_id, tid, a, b))

    def close_visits(self) -> None:
        for tid, (a, b, _) in list(self._open_visits.items()):
            self._record_visit(tid, a, b)
            self.log.info("visit", target=tid, start_s=a, end_s=b)
        self._open_visits.clear()

    # ------------------------------------------------------------------ views
    def attached(self) -> bool:
        return self.bus is not None

    def open_visit_ids(self) -> set[int]:
        # set() of the control loop's dict copies its int keys in one C call, under the GIL.
        return set(self._open_visits)

    def last_visit_ends(self) -> dict[int, float]:
        ledger = self.bus.ledger
        return {tid: end for tid in ledger.target_ids
                if (end := ledger.last_visit_end_s(tid)) is not None}

    def live_claims(self) -> dict[int, int | None]:
        """UAV id -> claimed target, for the UAVs whose liveliness token is up."""
        alive = self.bus.alive_uavs()
        return {uid: c.target_id for uid, c in self.bus.claims().items() if uid in alive}

    def peers(self, t: float) -> tuple[PeerView, ...]:
        alive = self.bus.alive_uavs()
        claims = self.bus.claims()
        peers = []
        for uid, s in self.bus.uav_states().items():
            if uid == self.uav_id or uid not in alive:
                continue
            dt = min(max(0.0, t - s.t_s), PEER_EXTRAPOLATE_MAX_S)
            c = claims.get(uid)
            peers.append(PeerView(uid, s.east_m + s.speed_m_s * dt * math.cos(s.heading_rad),
                                  s.north_m + s.speed_m_s * dt * math.sin(s.heading_rad),
                                  s.heading_rad, s.speed_m_s,
                                  c.target_id if c is not None else None))
        return tuple(peers)

    def targets(self, t: float) -> list[TargetView]:
        out = []
        for tid, ts in sorted(self.bus.target_states().items()):
            cached = self._trajectories.get(tid)
            if cached is None or cached[0] is not ts:
                cached = (ts, trajectory_of(ts))
                self._trajectories[tid] = cached   # one writer per thread key: a plain swap
            tr = cached[1]
            x, y = tr.position(t)
            out.append(TargetView(tid, x, y, tr))
        return out
