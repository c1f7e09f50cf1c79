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

import array
from collections import deque
from fractions import Fraction

import numpy as np

from mavsitl.geodesy import Home, LocalFrame
from mavsitl.sensors.config import SensorConfig
from mavsitl.sensors.magfield import MagneticField
from mavsitl.sensors.models import Barometer, Gps, Imu, Magnetometer
from mavsitl.sensors.samples import NOTHING, BaroSample, GpsSample, ImuSample, MagSample, SensorReadings

NEVER_US = 2**62
G_M_S2 = 9.80665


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


# Each sensor's tape row: its sample's fields in order, (name, kind, width); kind 'i' an integer, 'f' a
# float, 'F' a float array of that width (flattened). The row is t_us then the values.
TAPE_FIELDS: dict[str, tuple[tuple[str, str, int], ...]] = {
    "imu": (("t_us", "i", 1), ("accel_frd_m_s2", "F", 3), ("gyro_frd_rad_s", "F", 3)),
    "mag": (("t_us", "i", 1), ("field_frd_gauss", "F", 3)),
    "baro": (("t_us", "i", 1), ("pressure_hPa", "f", 1), ("temperature_degC", "f", 1),
             ("pressure_alt_m", "f", 1)),
    "gps": (("t_us", "i", 1), ("lat_deg", "f", 1), ("lon_deg", "f", 1), ("alt_msl_m", "f", 1),
            ("vel_ned_m_s", "F", 3), ("ground_speed_m_s", "f", 1), ("course_deg", "f", 1),
            ("eph_m", "f", 1), ("epv_m", "f", 1), ("fix_type", "i", 1), ("satellites_visible", "i", 1)),
}
SAMPLE_CLASSES = {"imu": ImuSample, "mag": MagSample, "baro": BaroSample, "gps": GpsSample}


class SensorTape:
    """One sensor's samples as rows of float64 numbers, appended by its model as it takes them (see
    :meth:`SensorSuite.start_tape`); the consumer takes the released rows in order."""

    def __init__(self, kind: str, channel: _Channel) -> None:
        self.kind = kind
        self.fields = TAPE_FIELDS[kind]
        self.sample_class = SAMPLE_CLASSES[kind]
        self.width = sum(w for _, _, w in self.fields)
        self.rows = array.array("d")
        self.taken = 0  # rows handed to the consumer (and cut from the front of ``rows``)
        self._channel = channel

    def append_sample(self, sample) -> None:
        """A sample object's numbers as its model would have appended them."""
        for name, _, width in self.fields:
            value = getattr(sample, name)
            if width == 1:
                self.rows.append(value)
            else:
                self.rows.extend(np.asarray(value, dtype=np.float64).tolist())

    def released(self) -> int:
        """How many rows so far are samples the suite has released (taken, not in its delay line)."""
        return self.taken + len(self.rows) // self.width - len(self._channel.pending)

    def take(self, upto: int) -> array.array:
        """The rows from the last one taken up to row ``upto`` (a count from the start), flat; they are
        cut from the tape."""
        n = (upto - self.taken) * self.width
        out = self.rows[:n]
        del self.rows[:n]
        self.taken = upto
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
        self._updated = False  # see start_tape

    def start_tape(self, max_rate_hz: float) -> dict[str, SensorTape] | None:
        """Have every enabled sensor append each sample's numbers to its :class:`SensorTape` as it takes
        it (~0.2 µs a sample): a consumer that wants the numbers of many samples copies them in bulk
        instead of reading the sample objects one by one (the Zenoh mirror's publisher process).

        With every sensor at most at ``max_rate_hz`` (the caller's block rate, e.g. 250 Hz), each
        released sample is the newest of its block, so the released rows are exactly the samples the
        autopilot gets; a faster sensor has samples the block skips, and then there is no tape (None).
        Nor before the first update: the first block also takes the samples at its start (t = 0).
        """
        if not self._updated or any(c.num * max_rate_hz < c.den * 1_000_000 for _, c in self._slots):
            return None
        tapes = {}
        for i, c in self._slots:
            kind = ("imu", "mag", "baro", "gps")[i]  # the _channels order
            tape = tapes[kind] = SensorTape(kind, c)
            for sample in c.pending:  # taken before the tape, released after it started
                tape.append_sample(sample)
            c.model.tape_put = tape.rows.fromlist
        return tapes

    def stop_tape(self) -> None:
        for _, c in self._slots:
            c.model.tape_put = None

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
        t = truth.t_us
        if t < self._next_event:
            return NOTHING
        self._updated = True
        got = [None, None, None, None]
        nxt = NEVER_US
        for i, c in self._slots:
            if c.next_event_us <= t:
                got[i] = c.poll(t, truth)
            if c.next_event_us < nxt:
                nxt = c.next_event_us
        self._next_event = nxt
        return SensorReadings(*got)

    @property
    def latest(self) -> SensorReadings:
        """The newest available sample of each sensor (None before its first)."""
        return SensorReadings(*(c.latest if c is not None else None for c in self._channels))
