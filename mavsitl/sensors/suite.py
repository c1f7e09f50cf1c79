"""The sensor suite: every sensor at its own rate and delay on the integer-µs simulation clock.

Schedule: sample k of a sensor at rate f is taken at ``t_k = ⌈k·10⁶/f⌉`` µs (exact rational
arithmetic, so 250 Hz is exactly the 4000 µs grid ``t = 4000·k`` and a second always holds f samples
when 10⁶/f is whole) and becomes available at ``t_k + round(delay·10⁶)``. The GPS starts at its
time to first fix.

Protocol with the simulator: step the physics to :meth:`SensorSuite.next_event_us` (the next sample
or release time), then call :meth:`SensorSuite.update` with the truth. Calling ``update`` more often
(e.g. every 1 kHz physics step) is fine and returns :data:`~mavsitl.sensors.samples.NOTHING` in
between; the streams are bit-identical either way. If the caller steps past a sample time, the sensor
samples the truth it is given, stamped with that truth's time, and uses the error row of the last
due slot, so the noise stays aligned with the schedule.

Random numbers: the injected Generator spawns one child per sensor (IMU, mag, baro, GPS, in that
order, whether enabled or not), so each stream depends only on the seed and its own configuration.
"""

from __future__ import annotations

from collections import deque
from fractions import Fraction

import numpy as np

from mavsitl.geodesy import Home, LocalFrame
from mavsitl.physics.airframe import G_M_S2
from mavsitl.sensors.config import SensorConfig
from mavsitl.sensors.magfield import MagneticField
from mavsitl.sensors.models import Barometer, Gps, Imu, Magnetometer
from mavsitl.sensors.samples import NOTHING, SensorReadings

NEVER_US = 2**62


class _Channel:
    """The schedule and delay line of one sensor."""

    __slots__ = ("model", "num", "den", "k", "t_next", "delay_us", "pending", "latest", "next_event_us")

    def __init__(self, model, rate_hz: float, delay_s: float, start_us: int) -> None:
        self.model = model
        period = Fraction(1_000_000) / Fraction(rate_hz)
        self.num, self.den = period.numerator, period.denominator
        self.k = max(0, ((start_us - 1) * self.den) // self.num + 1) if start_us > 0 else 0
        self.t_next = self.t_of(self.k)
        self.delay_us = int(round(delay_s * 1e6))
        self.pending: deque = deque()
        self.latest = None
        self.next_event_us = self.t_next  # the next sample or release time, kept current by poll()

    def t_of(self, k: int) -> int:
        return -((-k * self.num) // self.den)

    def poll(self, t_us: int, truth):
        """The newest sample released at t_us, or None."""
        out = None
        if t_us >= self.t_next:
            k = self.k
            stamp = self.t_next
            if t_us > stamp:
                k = (t_us * self.den) // self.num
                stamp = t_us
            sample = self.model.measure(k, stamp, truth)
            self.k = k + 1
            self.t_next = self.t_of(k + 1)
            if self.delay_us == 0:
                out = sample
            else:
                self.pending.append(sample)
        pending = self.pending
        while pending and pending[0].t_us + self.delay_us <= t_us:
            out = pending.popleft()
        if out is not None:
            self.latest = out
        nxt = self.t_next
        if pending:
            release = pending[0].t_us + self.delay_us
            if release < nxt:
                nxt = release
        self.next_event_us = nxt
        return out


class SensorSuite:
    """IMU, magnetometer, barometer and GPS of one vehicle; see the module docstring for the protocol."""

    def __init__(self, cfg: SensorConfig, rng: np.random.Generator, home: Home = Home(),  # noqa: B008 (frozen)
                 gravity_m_s2: float = G_M_S2, *, start_us: int = 0) -> None:
        self.cfg = cfg
        self.home = home
        self.frame = LocalFrame(home)
        imu_rng, mag_rng, baro_rng, gps_rng = rng.spawn(4)
        self.imu = Imu(cfg.imu, imu_rng, gravity_m_s2)
        self.mag = Magnetometer(cfg.mag, mag_rng, self.frame)
        self.baro = Barometer(cfg.baro, baro_rng, self.frame)
        self.gps = Gps(cfg.gps, gps_rng, self.frame)
        start_us = int(start_us)
        gps_start = max(start_us, int(round(cfg.gps.time_to_first_fix_s * 1e6)))
        self._channels: list[_Channel | None] = [
            _Channel(self.imu, cfg.imu.rate_hz, cfg.imu.delay_s, start_us) if cfg.imu.enabled else None,
            _Channel(self.mag, cfg.mag.rate_hz, cfg.mag.delay_s, start_us) if cfg.mag.enabled else None,
            _Channel(self.baro, cfg.baro.rate_hz, cfg.baro.delay_s, start_us) if cfg.baro.enabled else None,
            _Channel(self.gps, cfg.gps.rate_hz, cfg.gps.delay_s, gps_start) if cfg.gps.enabled else None,
        ]
        self._slots = [(i, c) for i, c in enumerate(self._channels) if c is not None]
        self._next_event = min((c.next_event_us for _, c in self._slots), default=NEVER_US)

    # The WMM reference at home, for links and tests that check HIL values against it.
    @property
    def mag_reference(self) -> MagneticField:
        return self.mag.reference

    @property
    def mag_reference_ned_gauss(self) -> np.ndarray:
        return np.array(self.mag.reference.ned_gauss)

    def next_event_us(self) -> int:
        """The simulation time (µs) of the next sample or release; NEVER_US if every sensor is off."""
        return self._next_event

    def update(self, truth) -> SensorReadings:
        """Samples that became available at ``truth.t_us``."""
        if truth.t_us < self._next_event:
            return NOTHING
        got = [None, None, None, None]
        self._poll(truth, got, True)
        return SensorReadings(*got)

    def update_into(self, truth, got: list) -> None:
        """:meth:`update`, for the engine's block: each new sample (imu, mag, baro, gps) replaces
        ``got[i]``, the others are left as they are (no SensorReadings per sensor instant)."""
        if truth.t_us >= self._next_event:
            self._poll(truth, got, False)

    def _poll(self, truth, got: list, keep_none: bool) -> None:
        t = truth.t_us
        nxt = NEVER_US
        for i, c in self._slots:
            if c.next_event_us <= t:
                sample = c.poll(t, truth)
                if sample is not None or keep_none:
                    got[i] = sample
            if c.next_event_us < nxt:
                nxt = c.next_event_us
        self._next_event = nxt

    @property
    def latest(self) -> SensorReadings:
        """The newest available sample of each sensor (None before its first)."""
        return SensorReadings(*(c.latest if c is not None else None for c in self._channels))
