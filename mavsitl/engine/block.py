"""One lockstep block of physics and sensors, shared by the in-process Simulator and the HIL server.

System state:  none of its own; it advances the vehicle (physics truth) and the sensor suite it is
               given.
System input:  the vehicle with its motor commands already set (held for the whole block), the
               sensor suite, the block length in µs.
System output: the newest IMU, magnetometer, barometer and GPS sample that became available in the
               block (None where none did); the vehicle ends at ``t_us + block_us``.
Parameters:    none.

Physics steps go straight to the next sensor instant (or the block end), one kernel call per
interval rather than one per step; the suite samples at every instant it is due, including the block
start (samples at t = 0 ride with the first block). Both callers go through here, so the same seed
gives the same flight in-process and over HIL, step for step.
"""

from __future__ import annotations

from typing import Any


def advance_block(vehicle: Any, sensors: Any, block_us: int) -> tuple[Any, Any, Any, Any]:
    """Step ``vehicle`` by ``block_us`` with ``sensors`` sampling on the way → (imu, mag, baro, gps)."""
    v, s = vehicle, sensors
    dt = v.dt_us
    t_end = v.t_us + block_us
    got = [None, None, None, None]  # the newest of each sensor in the block
    update_into = s.update_into
    while True:
        t = v.t_us
        if s.next_event_us() <= t:
            update_into(v, got)
        if t >= t_end:
            return got[0], got[1], got[2], got[3]
        n = (min(t_end, s.next_event_us()) - t + dt - 1) // dt
        v.step(n if n > 0 else 1)
