"""Ground-target emulator: publishes each scenario target's state and predicted trajectory on
the fleet bus, on the run's shared sim clock (`sunpatrol targets`, docs/fleet.md).

The prediction is the target's known trajectory (the paper assumes it is known): from now to
now + horizon_s it is exact, because the trajectory is piecewise linear in time and every
waypoint inside the window is sent.
"""

from __future__ import annotations

import signal
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from autonomy.scenario import Scenario
from autonomy.trajectory import Trajectory
from fleet.codec import MAX_TRAJECTORY_POINTS
from fleet.schema import TargetState, TrajectoryPoint
from sim_bridge.clock import SimClock


def target_state_at(trajectory: Trajectory, t_s: float, horizon_s: float) -> TargetState:
    """State at `t_s` and the path over [t_s, t_s + horizon_s] (at most the codec's limit of
    points: a window with more waypoints is cut short at the last one that fits)."""
    end_s = t_s + horizon_s
    inside = (trajectory.t_s > t_s) & (trajectory.t_s < end_s)
    times = np.concatenate([[t_s], trajectory.t_s[inside][:MAX_TRAJECTORY_POINTS - 2], [end_s]])
    if np.count_nonzero(inside) > MAX_TRAJECTORY_POINTS - 2:
        times = times[:-1]
    xy = trajectory.positions(times)
    vel_east, vel_north = trajectory.velocity(t_s)
    return TargetState(
        target_id=trajectory.target_id, t_s=float(t_s),
        east_m=float(xy[0, 0]), north_m=float(xy[0, 1]),
        vel_east_m_s=vel_east, vel_north_m_s=vel_north,
        trajectory=tuple(TrajectoryPoint(float(t), float(e), float(n))
                         for t, (e, n) in zip(times, xy)))


@dataclass(frozen=True)
class TargetsConfig:
    scenario: Scenario
    zenoh_config_file: Path
    fleet: str = "default"
    listen: tuple[str, ...] | None = None
    connect: tuple[str, ...] | None = None
    speedup: float = 1.0
    epoch_unix_s: float | None = None
    rate_hz: float = 2.0            # publications per sim second, every target
    duration_s: float | None = None  # stop at this sim time (None: until SIGTERM/SIGINT)


def main(config: TargetsConfig, clock: SimClock | None = None) -> int:
    # Imported here so the pure part above does not pull zenoh in.
    from fleet.bus import BusConfig, FleetBus, TargetEmulatorRole

    if clock is None:
        epoch = config.epoch_unix_s if config.epoch_unix_s is not None else time.time()
        clock = SimClock(epoch, config.speedup)
    trajectories = [Trajectory.from_spec(t) for t in config.scenario.targets]
    horizon_s = config.scenario.planner.horizon_s
    period_s = 1.0 / config.rate_hz
    stop = threading.Event()
    previous = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGTERM,
                                                                       signal.SIGINT)}
    bus_config = BusConfig(config.zenoh_config_file, fleet=config.fleet, listen=config.listen,
                           connect=config.connect)
    published = 0
    try:
        with FleetBus(bus_config, TargetEmulatorRole(), now_s=clock.now_s) as bus:
            next_s = max(0.0, clock.now_s())
            while not stop.is_set():
                now_s = clock.now_s()
                if config.duration_s is not None and now_s >= config.duration_s:
                    break
                if now_s >= next_s:
                    for trajectory in trajectories:
                        bus.publish_target_state(target_state_at(trajectory, now_s, horizon_s))
                        published += 1
                    next_s = max(next_s + period_s, now_s)
                clock.sleep_until(next_s)
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
    print(f"targets: published {published} target states for {len(trajectories)} targets",
          flush=True)
    return 0
