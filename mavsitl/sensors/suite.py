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


class _RowsSoFar:
    """A stopped tape's end: the chunk and offset its model's rows had reached."""

    __slots__ = ("width", "flat", "at")

    def __init__(self, width: int, flat: np.ndarray, at: int) -> None:
        self.width, self.flat, self.at = width, flat, at


class SensorTape:
    """One sensor's samples since the tape started, as the float64 rows its model wrote them
    (:class:`~mavsitl.sensors.models.SampleRows`, laid out as ``TAPE_FIELDS``); the consumer takes the
    released ones in order. Nothing is copied until it takes them."""

    def __init__(self, kind: str, channel: _Channel, store, kept: list, start: int) -> None:
        self.kind = kind
        self.fields = TAPE_FIELDS[kind]
        self.sample_class = SAMPLE_CLASSES[kind]
        self.width = store.width
        self.taken = 0  # rows handed to the consumer
        self._channel = channel
        self._store = store
        self._kept = kept  # the store's full chunks since the start, oldest first; the first is read from _pos
        self._pos = start  # offset of the next row to take, in _kept[0] if any, else in the store's chunk
        self._final: int | None = None  # released() when stopped

    def stop(self) -> None:
        """Take no rows written from now on (SensorSuite.stop_tape): those released so far stay."""
        self._final = self.released()
        store = self._store
        self._store = _RowsSoFar(store.width, store.flat, store.at)

    def _unread(self) -> int:
        """Floats written and not taken yet."""
        kept, store = self._kept, self._store
        if not kept:
            return store.at - self._pos
        return sum(map(len, kept)) - self._pos + store.at

    def released(self) -> int:
        """How many rows so far are samples the suite has released (taken, not in its delay line)."""
        if self._final is not None:
            return self._final
        return self.taken + self._unread() // self.width - len(self._channel.pending)

    def take(self, upto: int) -> np.ndarray:
        """The rows from the last one taken up to row ``upto`` (a count from the start), flat (a view
        when they lie in one chunk)."""
        need = (upto - self.taken) * self.width
        if need < 0 or need > self._unread():
            raise ValueError(f"{self.kind} tape: cannot take up to row {upto} (taken {self.taken}, "
                             f"written {self.taken + self._unread() // self.width})")
        kept, parts = self._kept, []
        while need:
            flat = kept[0] if kept else self._store.flat
            n = min(need, (len(flat) if kept else self._store.at) - self._pos)
            parts.append(flat[self._pos:self._pos + n])
            self._pos += n
            need -= n
            if kept and self._pos == len(flat):
                del kept[0]
                self._pos = 0
        self.taken = upto
        if len(parts) == 1:
            return parts[0]
        return np.concatenate(parts) if parts else np.empty(0)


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
        self._tapes: list[SensorTape] = []

    def start_tape(self, max_rate_hz: float) -> dict[str, SensorTape] | None:
        """A :class:`SensorTape` per enabled sensor: the rows its model writes for every sample anyway,
        from the samples still in its delay line on: a consumer that wants the numbers of many samples
        copies them in bulk, and the loop does nothing more per sample (the Zenoh mirror's publisher
        process). One tape per suite at a time: starting again replaces the last ones.

        With every sensor at most at ``max_rate_hz`` (the caller's block rate, e.g. 250 Hz), each
        released sample is the newest of its block, so the released rows are exactly the samples the
        autopilot gets; a faster sensor has samples the block skips, and then there is no tape (None).
        Nor before the first update: the first block also takes the samples at its start (t = 0); nor
        when a delay line holds more samples than a chunk of rows.
        """
        if not self._updated or any(c.num * max_rate_hz < c.den * 1_000_000 for _, c in self._slots):
            return None
        starts = {}
        for i, c in self._slots:
            # The samples in the delay line were taken last: their rows end the model's rows.
            store, back = c.model.rows, len(c.pending) * c.model.rows.width
            if back <= store.at:
                starts[i] = ([], store.at - back)
            elif store.prev is not None and back - store.at <= len(store.prev):
                starts[i] = ([store.prev], len(store.prev) - (back - store.at))
            else:
                return None
        self.stop_tape()
        tapes = {}
        for i, c in self._slots:
            kind = ("imu", "mag", "baro", "gps")[i]  # the _channels order
            kept, start = starts[i]
            c.model.rows.kept = kept
            tapes[kind] = SensorTape(kind, c, c.model.rows, kept, start)
        self._tapes = list(tapes.values())
        return tapes

    def stop_tape(self) -> None:
        """The tapes take no more rows; the models keep no chunks for them."""
        for tape in self._tapes:
            tape.stop()
        self._tapes = []
        for _, c in self._slots:
            c.model.rows.kept = None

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
