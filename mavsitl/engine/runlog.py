"""A run's log file, for every backend: the engine's rows, the raw sensor samples, and (a .tlog) the
frames the vehicle sent its ground stations.

:func:`open_run_log` opens the writer of the path's format (:mod:`mavsitl.engine.recorder`), streams
the engine's rows to it (``Engine.record_to``) and adds an ``on_step`` hook that hands it every new
sensor sample the backend got (``engine.readings``: what the autopilot saw, faults applied), each at
its own rate and once (a slower IMU's repeated sample is not written again). The hook reads
``engine.readings`` instead of ``engine.keep_readings()``, whose one consumer may be the Zenoh mirror.

Metadata of every log (:func:`run_metadata`): the mavsitl version, airframe name, its file and that
file's SHA-256, model level, autopilot, seed, home, log rate, the start instant (``start_unix_us``:
the UNIX time the log's simulated t = 0 maps to, for the formats that stamp wall-clock times) and
whatever the caller adds (``scenario``); the units and docs of every column are the schemas'.
"""

from __future__ import annotations

import hashlib
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from mavsitl.engine.core import log_metadata, log_schema
from mavsitl.engine.recorder import Column, LogSchema, LogWriter, log_format, open_log_writer

__all__ = ["SENSOR_STREAMS", "LogHandle", "SensorTap", "attach_log_writer", "file_sha256", "open_run_log",
           "run_metadata", "sensor_streams"]

_I64 = np.dtype(np.int64)

# Stream -> columns, in the order of mavsitl.sensors.samples (units in the names, as there).
SENSOR_STREAMS: dict[str, tuple[Column, ...]] = {
    "imu": (Column("t_s", 0, "s", "sample time (truth sampled)"),
            Column("accel_frd_m_s2", 3, "m/s^2", "specific force, sensor axes (FRD)"),
            Column("gyro_frd_rad_s", 3, "rad/s", "angular rate, sensor axes (FRD)")),
    "mag": (Column("t_s", 0, "s", "sample time"),
            Column("field_frd_gauss", 3, "gauss", "magnetic flux density, sensor axes (FRD)")),
    "baro": (Column("t_s", 0, "s", "sample time"),
             Column("pressure_hPa", 0, "hPa", "absolute static pressure"),
             Column("temperature_degC", 0, "degC", "temperature"),
             Column("pressure_alt_m", 0, "m", "ISA standard-day altitude of the pressure")),
    "gps": (Column("t_s", 0, "s", "sample time"),
            Column("lat_deg", 0, "deg", "latitude, WGS-84"),
            Column("lon_deg", 0, "deg", "longitude, WGS-84"),
            Column("alt_msl_m", 0, "m", "altitude above mean sea level"),
            Column("vel_ned_m_s", 3, "m/s", "velocity, NED"),
            Column("ground_speed_m_s", 0, "m/s", "ground speed"),
            Column("course_deg", 0, "deg", "course over ground from true north"),
            Column("eph_m", 0, "m", "1-sigma horizontal accuracy"),
            Column("epv_m", 0, "m", "1-sigma vertical accuracy"),
            Column("fix_type", 0, "1", "GPS_FIX_TYPE (3 = 3D)", _I64),
            Column("satellites_visible", 0, "1", "satellites visible", _I64)),
}


def sensor_streams() -> dict[str, LogSchema]:
    return {name: LogSchema(cols) for name, cols in SENSOR_STREAMS.items()}


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 16), b""):
            h.update(block)
    return h.hexdigest()


def run_metadata(engine: Any, *, airframe_file: str | Path | None = None, **extra: Any) -> dict:
    """:func:`mavsitl.engine.core.log_metadata` plus the airframe file and its hash, the start instant
    and ``extra``."""
    meta = log_metadata(engine, **extra)
    if airframe_file is not None:
        meta["airframe_file"] = str(airframe_file)
        try:
            meta["airframe_sha256"] = file_sha256(airframe_file)
        except OSError:
            meta["airframe_sha256"] = None  # a preset inside a zip: the version says which one
    meta.setdefault("start_unix_us", int(time.time() * 1e6))
    meta["units"] = "SI; vectors NED (world) or FRD (body), quaternions [w, x, y, z] FRD->NED"
    return meta


class SensorTap:
    """The ``on_step`` hook that writes each new sensor sample once (mag and baro before the IMU sample
    of their block: a .tlog packs them into that block's HIL_SENSOR).

    For a writer that takes batches (``batch_samples``: .npz, .mcap, .csv) a block costs one list
    append: the tap keeps the block's readings (immutable samples, so a reference is a copy) and the
    writer pulls them (:meth:`drain`) before each flush, as columns, one numpy conversion per stream
    and second instead of one row assignment per sample (~5 µs each, 2 samples a block: 10 µs of a
    ~170 µs block at --speed max)."""

    def __init__(self, writer: LogWriter) -> None:
        self.add = writer.add_sample
        self._last: list[Any] = [None, None, None, None]
        self._writer = writer
        self._pending: list[Any] = []
        self.hook: Callable[[Any], None] = self
        if writer.batch_samples:
            writer.add_sample_source(self.drain)
            self.hook = self.keep

    def keep(self, engine: Any) -> None:
        """The hook for a writer that takes batches."""
        self._pending.append(engine.readings)

    def __call__(self, engine: Any) -> None:
        r = engine.readings
        last = self._last
        add = self.add
        mag, baro, imu, gps = r.mag, r.baro, r.imu, r.gps
        if mag is not None and mag is not last[0]:
            last[0] = mag
            add("mag", (mag.t_us * 1e-6, mag.field_frd_gauss))
        if baro is not None and baro is not last[1]:
            last[1] = baro
            add("baro", (baro.t_us * 1e-6, baro.pressure_hPa, baro.temperature_degC, baro.pressure_alt_m))
        if imu is not None and imu is not last[2]:
            last[2] = imu
            add("imu", (imu.t_us * 1e-6, imu.accel_frd_m_s2, imu.gyro_frd_rad_s))
        if gps is not None and gps is not last[3]:
            last[3] = gps
            add("gps", (gps.t_us * 1e-6, gps.lat_deg, gps.lon_deg, gps.alt_msl_m, gps.vel_ned_m_s,
                        gps.ground_speed_m_s, gps.course_deg, gps.eph_m, gps.epv_m, gps.fix_type,
                        gps.satellites_visible))

    def _new(self, samples: list[Any], k: int) -> list[Any]:
        """The samples not seen before (a slower sensor repeats its last sample over blocks)."""
        out = []
        last = self._last[k]
        for s in samples:
            if s is not None and s is not last:
                out.append(s)
                last = s
        self._last[k] = last
        return out

    def drain(self) -> None:
        """Hand the kept readings to the writer, as columns per stream."""
        rs, self._pending = self._pending, []
        if not rs:
            return
        add = self._writer.add_samples
        mag = self._new([r.mag for r in rs], 0)
        if mag:
            add("mag", (_t_s(mag), np.array([s.field_frd_gauss for s in mag], dtype=float)))
        baro = self._new([r.baro for r in rs], 1)
        if baro:
            add("baro", (_t_s(baro), np.array([s.pressure_hPa for s in baro], dtype=float),
                         np.array([s.temperature_degC for s in baro], dtype=float),
                         np.array([s.pressure_alt_m for s in baro], dtype=float)))
        imu = self._new([r.imu for r in rs], 2)
        if imu:
            add("imu", (_t_s(imu), np.array([s.accel_frd_m_s2 for s in imu], dtype=float),
                        np.array([s.gyro_frd_rad_s for s in imu], dtype=float)))
        gps = self._new([r.gps for r in rs], 3)
        if gps:
            def col(name: str, dt: Any = float) -> np.ndarray:
                return np.array([getattr(s, name) for s in gps], dtype=dt)

            add("gps", (_t_s(gps), col("lat_deg"), col("lon_deg"), col("alt_msl_m"), col("vel_ned_m_s"),
                        col("ground_speed_m_s"), col("course_deg"), col("eph_m"), col("epv_m"),
                        col("fix_type", np.int64), col("satellites_visible", np.int64)))


def _t_s(samples: list[Any]) -> np.ndarray:
    # µs to s as the per-sample path does it (t_us * 1e-6 in float64), bit for bit.
    return np.array([s.t_us for s in samples], dtype=np.int64) * 1e-6


def open_run_log(engine: Any, path: str | Path, *, airframe_file: str | Path | None = None,
                 sensors: bool = True, vehicle_frames: bool = False, system_id: int = 1,
                 **metadata: Any) -> LogWriter:
    """Stream ``engine``'s log to ``path`` (the extension picks the format), closed with the engine.

    ``sensors``: also the raw samples (streams ``imu``, ``mag``, ``baro``, ``gps``). ``vehicle_frames``:
    the caller will hand the writer the frames the vehicle sends (``frame_tap``); a .tlog then
    writes no telemetry of its own made from the rows. ``system_id``: the vehicle's MAVLink system
    id, 1 + its instance (the frames a .tlog makes carry it; every log's metadata says it). Raises
    ValueError naming a bad path."""
    meta = run_metadata(engine, airframe_file=airframe_file, system_id=system_id, **metadata)
    opts: dict[str, Any] = {"streams": sensor_streams() if sensors else {}}
    if log_format(path) == ".tlog":
        opts["system_id"] = system_id
    writer = open_log_writer(path, log_schema(engine.airframe.n_rotors), meta, **opts)
    if hasattr(writer, "vehicle_frames"):
        writer.vehicle_frames = bool(vehicle_frames)
    engine.record_to(writer)
    if sensors:
        engine.on_step.append(SensorTap(writer).hook)
    return writer


def frame_tap(engine: Any, writer: LogWriter) -> Callable[[bytes], None]:
    """A callback for a link's outgoing frames: each goes to ``writer`` stamped with the engine's
    simulated time (only formats that keep frames do anything with it)."""
    if not writer.takes_frames:
        return lambda frame: None
    add = writer.add_frame
    return lambda frame: add(engine.t_us, frame)


class LogHandle:
    """A log streaming from an engine (:func:`attach_log_writer`): ``finish(**end)`` adds what is known
    only at the end (outcome, touchdowns, checks) and closes it; ``detach()`` stops the recording and
    leaves the file open for a ``finish`` after the engine is gone (a scenario's checks are judged
    after its run). Until one of them, the engine closes the log with itself (Ctrl-C, an error)."""

    def __init__(self, engine: Any, writer: LogWriter, hooks: list[Callable[[Any], None]]) -> None:
        self.engine: Any = engine
        self.writer = writer
        self._hooks = hooks

    @property
    def path(self) -> Path:
        return self.writer.path

    @property
    def n(self) -> int:
        return self.writer.n

    @property
    def closed(self) -> bool:
        return self.writer.closed

    def detach(self) -> None:
        """Stop recording: the engine neither feeds nor closes the writer any more."""
        e, self.engine = self.engine, None
        if e is None:
            return
        if self.writer in e._recorders:
            e._recorders.remove(self.writer)
        for h in self._hooks:
            if h in e.on_step:
                e.on_step.remove(h)

    def finish(self, **end_metadata: Any) -> None:
        """Detach, add ``end_metadata`` (JSON values) to the log's metadata, close it (written whole).
        Later calls do nothing; after the engine closed the log, the metadata cannot be added (a
        ValueError says so)."""
        self.detach()
        if self.writer.closed:
            if end_metadata:
                raise ValueError(f"log file {str(self.writer.path)!r}: closed with its engine before "
                                 "finish(); finish() before the engine closes")
            return
        try:
            if end_metadata:
                self.writer.end_metadata(**end_metadata)
        finally:
            self.writer.close()


def attach_log_writer(engine: Any, path: str | Path, meta: Any = None, *,
                      airframe_file: str | Path | None = None, sensors: bool = True,
                      system_id: int = 1) -> LogHandle:
    """Stream ``engine``'s rows and raw sensor samples to ``path`` while it runs, as ``mavsitl run
    --log`` does (:func:`open_run_log`), ``meta`` (a mapping: the scenario, ...) merged over the run's
    metadata. Returns the :class:`LogHandle` to ``finish(**end_metadata)``. Raises ValueError naming a
    path it cannot write, before any block runs."""
    extra = dict(meta or {})
    airframe_file = extra.pop("airframe_file", airframe_file)
    extra.pop("system_id", None)
    before = list(engine.on_step)
    writer = open_run_log(engine, path, airframe_file=airframe_file, sensors=sensors,
                          system_id=system_id, **extra)
    hooks = [h for h in engine.on_step if not any(h is b for b in before)]
    return LogHandle(engine, writer, hooks)
