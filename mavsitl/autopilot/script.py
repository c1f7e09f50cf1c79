"""A scripted flight driven through the autopilot's command surface, tick by tick.

``FlightScript.step(ap)`` is called after every ``Autopilot.update`` — by a Simulator ``on_step`` hook
in-process, or by ``mavsitl autopilot --hil`` after each HIL_SENSOR — so a scripted flight issues its
commands at the same simulated instants both ways. The standard flight of the tests and the bench:
wait for the pre-arm checks, arm, take off, hold, fly a mission (ending with RTL), land, disarm.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

from mavsitl.geodesy import Home, LocalFrame
from mavsitl.mission import MissionItem


@dataclasses.dataclass(frozen=True, slots=True)
class FlightPlan:
    takeoff_alt_m: float = 10.0
    hold_s: float = 30.0
    mission: tuple[MissionItem, ...] = ()
    arm_timeout_s: float = 60.0


def square_mission(
    home: Home,
    *,
    side_m: float = 50.0,
    alt_rel_m: float = 10.0,
    corner_ned_m: tuple[float, float] = (10.0, 10.0),
    acceptance_m: float = 2.0,
    return_to_launch: bool = True,
) -> tuple[MissionItem, ...]:
    """Four waypoints on a square (first corner at ``corner_ned_m`` from home), then RTL."""
    frame = LocalFrame(home)
    n0, e0 = corner_ned_m
    corners = [(n0, e0), (n0 + side_m, e0), (n0 + side_m, e0 + side_m), (n0, e0 + side_m)]
    items = []
    for i, (n, e) in enumerate(corners):
        lat, lon, _ = frame.to_geodetic(n, e, -alt_rel_m)
        items.append(MissionItem.waypoint(i, lat, lon, alt_rel_m, acceptance_radius_m=acceptance_m))
    if return_to_launch:
        items.append(MissionItem.return_to_launch(len(items)))
    return tuple(items)


class FlightScript:
    """States: wait_prearm → climb → hold → mission → done (or failed, with the reason)."""

    def __init__(self, plan: FlightPlan) -> None:
        self.plan = plan
        self.state = "wait_prearm"
        self.failure = ""
        self.t_hold_start_us = -1
        self.t_mission_start_us = -1
        self.t_done_us = -1

    @property
    def done(self) -> bool:
        return self.state in ("done", "failed")

    def _fail(self, why: str) -> None:
        self.state = "failed"
        self.failure = why

    def step(self, ap) -> None:
        t = ap.t_us
        st = self.state
        if st == "wait_prearm":
            if ap.prearm_check()[0]:
                ok, why = ap.arm()
                if not ok:
                    return self._fail(why)
                ok, why = ap.takeoff(self.plan.takeoff_alt_m)
                if not ok:
                    return self._fail(why)
                self.state = "climb"
            elif t > self.plan.arm_timeout_s * 1e6:
                self._fail(f"pre-arm checks still failing at {t * 1e-6:.1f} s: {ap.prearm_check()[1]}")
        elif st == "climb":
            if ap.mode.px4_name == "AUTO.LOITER":
                self.state = "hold"
                self.t_hold_start_us = t
        elif st == "hold":
            if t - self.t_hold_start_us >= self.plan.hold_s * 1e6:
                if not self.plan.mission:
                    ap.land()
                    self.state = "landing"
                    return
                ok, why = ap.load_mission(self.plan.mission)
                if not ok:
                    return self._fail(why)
                ok, why = ap.start_mission()
                if not ok:
                    return self._fail(why)
                self.state = "mission"
                self.t_mission_start_us = t
        elif st in ("mission", "landing"):
            if not ap.armed:
                self.state = "done"
                self.t_done_us = t
        if not ap.armed and st in ("climb", "hold"):
            self._fail(f"disarmed unexpectedly in state {st}")


def standard_plan(
    home: Home,
    *,
    hold_s: float = 30.0,
    takeoff_alt_m: float = 10.0,
    mission: Sequence[MissionItem] | None = None,
) -> FlightPlan:
    return FlightPlan(
        takeoff_alt_m=takeoff_alt_m,
        hold_s=hold_s,
        mission=tuple(mission) if mission is not None else square_mission(home, alt_rel_m=takeoff_alt_m),
    )


__all__ = ["FlightPlan", "FlightScript", "square_mission", "standard_plan"]
