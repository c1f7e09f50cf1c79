"""``.tlog``: a MAVLink telemetry log as QGroundControl and MAVProxy write it.

Each MAVLink 2 frame is preceded by its 64-bit big-endian timestamp, µs since the UNIX epoch (what
pymavlink's ``mavutil.mavlogfile`` reads, and so MAVExplorer and ``mavlogdump.py``; MAVProxy keeps the
low two bits for a link number: they are 0 here, link 0). Times are the run's ``start_unix_us`` plus
the simulated time, so a replay runs in simulated time; a timestamp never goes back.

What it holds:

- the frames the vehicle sent on its ground-station link (``add_frame``; ``mavsitl run`` hands over
  every datagram of its first link, the one QGroundControl listens to), as they went out: HEARTBEAT,
  SYS_STATUS, ATTITUDE, GLOBAL_POSITION_INT, STATUSTEXT, ... with their own system id and sequence;
- when nothing hands frames over (``vehicle_frames`` False: a mission, ``--no-gcs``, PX4 over HIL,
  which talks to ground stations itself), a HEARTBEAT at 1 Hz, ATTITUDE and GLOBAL_POSITION_INT at
  the log rate made from the rows (the estimate where the autopilot gives one, else the truth), from
  component 1 of ``system_id``, so a replay still shows the vehicle. ``system_id`` is the vehicle's:
  1 + the instance (``--instance N``), as PX4's MAV_SYS_ID and the built-in vehicle's GCS link, and
  every frame written here carries it, so two instances' logs replay as two vehicles;
- from component 51 (the simulator's id on the HIL link, as jMAVSim): the truth as
  HIL_STATE_QUATERNION at the log rate (acceleration: the difference of the velocities of two rows),
  the motor commands applied as HIL_ACTUATOR_CONTROLS (mode 128 when armed), and the sensor samples
  as the autopilot got them: HIL_SENSOR per IMU sample (with the magnetometer and barometer groups
  in ``fields_updated`` when they were new in that block) and HIL_GPS per GPS sample — the very
  encoders of the HIL link (:class:`mavsitl.link.hil.HilCodec`), so units and saturation are PX4's;
- a STATUSTEXT from component 51 first, ``mavsitl <version> log: airframe=... model=... seed=...
  autopilot=... rotors=... home=lat,lon,alt start_unix_us=...`` (in 50-byte chunks with an id), and
  a STATUSTEXT per touchdown at the end (``mavsitl log`` reads them), and last ``mavsitl log end
  rows=N``: a file without it was not closed by its run.

Frames are collected in memory and written every ``flush_rows`` rows (1 s at 50 Hz): a SIGKILL loses
at most that and may leave half a frame at the end, which pymavlink reads as BAD_DATA and stops at.
"""

from __future__ import annotations

import math
import os
import struct
from collections.abc import Mapping
from typing import Any

import numpy as np

from mavsitl.engine.logformats import StreamingWriter
from mavsitl.engine.recorder import LogSchema

__all__ = ["END_TEXT", "SIM_COMPONENT", "TlogWriter", "header_text"]

SIM_COMPONENT = 51
END_TEXT = "mavsitl log end"
_TS = struct.Struct(">Q")


def header_text(meta: Mapping[str, Any], n_rotors: int) -> str:
    """The first STATUSTEXT: ``mavsitl <version> log: key=value ...`` (parsed by ``read.parse_header``)."""
    home = meta.get("home") or {}
    parts = [f"airframe={meta.get('airframe', '?')}", f"model={meta.get('model_level', '?')}",
             f"seed={meta.get('seed', '?')}", f"autopilot={meta.get('autopilot', '?')}",
             f"rotors={n_rotors}"]
    if home:
        parts.append(f"home={home['lat_deg']:.7f},{home['lon_deg']:.7f},{home['alt_msl_m']:.3f}")
    parts.append(f"start_unix_us={int(meta.get('start_unix_us', 0))}")
    return f"mavsitl {meta.get('mavsitl_version', '?')} log: " + " ".join(parts)


class TlogWriter(StreamingWriter):
    suffix = ".tlog"
    takes_frames = True

    def __init__(self, path: str | os.PathLike[str], schema: LogSchema,
                 metadata: Mapping[str, Any] | None = None, *,
                 streams: Mapping[str, LogSchema] | None = None, flush_rows: int = 50,
                 vehicle_frames: bool = False, system_id: int = 1) -> None:
        if isinstance(system_id, bool) or not isinstance(system_id, int) or not 1 <= system_id <= 255:
            raise ValueError(f"log file {str(path)!r}: system_id: expected an int 1..255, got {system_id!r}")
        super().__init__(path, schema, metadata, streams=streams, flush_rows=flush_rows)
        from pymavlink.dialects.v20 import common as mav

        from mavsitl.geodesy import Home, LocalFrame
        from mavsitl.link.hil import HilCodec, mav_type_for_rotors, new_mavlink

        self._mav = mav
        self.vehicle_frames = vehicle_frames
        self.system_id = system_id
        self._codec = HilCodec(system_id, SIM_COMPONENT)
        self._sim = new_mavlink(system_id, SIM_COMPONENT)  # the simulator's other messages (STATUSTEXT, ...)
        self._ap = new_mavlink(system_id, 1)  # the telemetry made from the rows
        home = self.metadata.get("home") or {}
        self._frame = LocalFrame(Home(**home) if home else Home())
        self._t0_us = int(self.metadata.get("start_unix_us", 0))
        self._ix = {name: i for i, name in enumerate(schema.names)}
        n_u = next((c.width for c in schema.columns if c.name == "u"), 4)
        self._mav_type = mav_type_for_rotors(max(n_u, 4))
        self._buf = bytearray()
        self._last_us = 0  # the newest timestamp written: no frame goes back in time
        self._prev_v: tuple[float, np.ndarray] | None = None
        self._next_hb_us = 0
        self._text_id = 0
        self._pending_mag = None
        self._pending_baro = None
        from mavsitl.sensors.samples import BaroSample, GpsSample, ImuSample, MagSample

        self._Imu, self._Mag, self._Baro, self._Gps = ImuSample, MagSample, BaroSample, GpsSample
        try:
            self._fh = open(self.path, "wb", buffering=0)
        except OSError as exc:
            raise ValueError(f"log file {str(path)!r}: {exc.strerror or exc}") from None
        self._statustext(mav.MAV_SEVERITY_INFO, header_text(self.metadata, n_u))

    # Frames -------------------------------------------------------------------------------------------

    def _put(self, t_us: int, frame: bytes) -> None:
        ts = max(self._t0_us + int(t_us), self._last_us) & ~3
        self._last_us = ts
        self._buf += _TS.pack(ts)
        self._buf += frame

    def add_frame(self, t_us: int, frame: bytes) -> None:
        if not self._closed:
            self._put(t_us, frame)

    def _statustext(self, severity: int, text: str, t_us: int = 0) -> None:
        raw = text.encode("utf-8", "replace")
        m = self._sim
        chunks = [raw[k:k + 50] for k in range(0, max(len(raw), 1), 50)]
        # A text over 50 bytes goes in chunks with an id, as the GCS link sends one (MAVLink 2). The
        # last chunk holds the text's NUL: a text of a multiple of 50 bytes ends with an empty one,
        # or a reader would wait for a chunk that never comes.
        if len(chunks) > 1 and len(raw) % 50 == 0:
            chunks.append(b"")
        if len(chunks) > 1:
            self._text_id = self._text_id % 65535 + 1
        text_id = self._text_id if len(chunks) > 1 else 0
        for k, c in enumerate(chunks):
            msg = m.statustext_encode(severity, c.ljust(50, b"\0"), text_id, k)
            self._put(t_us, self._pack(m, msg))

    def _pack(self, m: Any, msg: Any) -> bytes:
        data = msg.pack(m)
        m.seq = (m.seq + 1) % 256
        return data

    # Rows and samples ---------------------------------------------------------------------------------

    def add(self, values: tuple) -> None:
        self._check_open("add")
        from mavsitl.link.hil import TruthSample, to_mavlink_hil_actuator_controls

        ix = self._ix
        t_s = float(values[ix["t_s"]])
        t_us = int(round(t_s * 1e6))
        p = np.asarray(values[ix["p_ned_m"]], dtype=float)
        v = np.array(values[ix["v_ned_m_s"]], dtype=float)
        q = np.array(values[ix["q_nb_wxyz"]], dtype=float)
        w = np.array(values[ix["w_frd_rad_s"]], dtype=float)
        prev = self._prev_v
        a = (v - prev[1]) / (t_s - prev[0]) if prev is not None and t_s > prev[0] else np.zeros(3)
        self._prev_v = (t_s, v)
        lat, lon, alt = self._frame.to_geodetic(float(p[0]), float(p[1]), float(p[2]))
        air = v - np.asarray(values[ix["wind_ned_m_s"]], dtype=float) if "wind_ned_m_s" in ix else v
        truth = TruthSample(t_us=t_us, q_nb_wxyz=q, w_frd_rad_s=w, lat_deg=lat, lon_deg=lon, alt_msl_m=alt,
                            v_ned_m_s=v, a_ned_m_s2=np.asarray(a, dtype=float),
                            airspeed_m_s=float(np.linalg.norm(air)))
        self._put(t_us, self._codec.pack_hil_state_quaternion(truth))
        armed = bool(values[ix["armed"]])
        u = np.asarray(values[ix["u"]], dtype=float)
        self._put(t_us, self._codec.pack(to_mavlink_hil_actuator_controls(t_us, u, armed, lockstep=False)))
        if not self.vehicle_frames:
            self._telemetry(t_us, values, truth, armed)
        self._row_added()

    def _telemetry(self, t_us: int, values: tuple, truth: Any, armed: bool) -> None:
        """HEARTBEAT, ATTITUDE and GLOBAL_POSITION_INT from a row, for a log no link fed."""
        from mavsitl.frames import euler_from_quat

        mav, m, ix = self._mav, self._ap, self._ix
        if t_us >= self._next_hb_us:
            self._next_hb_us = t_us + 1_000_000
            base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mav.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
            self._put(t_us, self._pack(m, m.heartbeat_encode(
                self._mav_type, mav.MAV_AUTOPILOT_PX4, base, int(values[ix["custom_mode"]]) & 0xFFFFFFFF,
                mav.MAV_STATE_ACTIVE if armed else mav.MAV_STATE_STANDBY)))
        q = np.asarray(values[ix["est_q_nb_wxyz"]], dtype=float)
        if not np.all(np.isfinite(q)):
            q = truth.q_nb_wxyz
        p = np.asarray(values[ix["est_p_ned_m"]], dtype=float)
        v = np.asarray(values[ix["est_v_ned_m_s"]], dtype=float)
        if np.all(np.isfinite(p)) and np.all(np.isfinite(v)):
            lat, lon, alt = self._frame.to_geodetic(float(p[0]), float(p[1]), float(p[2]))
        else:
            lat, lon, alt, v = truth.lat_deg, truth.lon_deg, truth.alt_msl_m, truth.v_ned_m_s
            p = np.asarray(values[ix["p_ned_m"]], dtype=float)
        roll, pitch, yaw = (float(x) for x in euler_from_quat(q))
        w = truth.w_frd_rad_s
        t_ms = (t_us // 1000) & 0xFFFFFFFF
        self._put(t_us, self._pack(m, m.attitude_encode(t_ms, roll, pitch, yaw, float(w[0]), float(w[1]),
                                                        float(w[2]))))
        hdg = int(round(math.degrees(yaw) % 360.0 * 100.0)) % 36000

        def i16(x: float) -> int:
            return max(-32768, min(32767, int(round(x))))

        self._put(t_us, self._pack(m, m.global_position_int_encode(
            t_ms, int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1e3)),
            int(round(-float(p[2]) * 1e3)), i16(v[0] * 100), i16(v[1] * 100), i16(v[2] * 100), hdg)))

    def add_sample(self, stream: str, values: tuple) -> None:
        if stream not in self.streams:
            super().add_sample(stream, values)
        self._check_open("add_sample")
        self.sample_counts[stream] += 1
        t_us = int(round(float(values[0]) * 1e6))
        if stream == "mag":
            self._pending_mag = self._Mag(t_us, np.asarray(values[1], dtype=float))
        elif stream == "baro":
            self._pending_baro = self._Baro(t_us, float(values[1]), float(values[2]), float(values[3]))
        elif stream == "imu":
            imu = self._Imu(t_us, np.asarray(values[1], dtype=float), np.asarray(values[2], dtype=float))
            self._put(t_us, self._codec.pack_hil_sensor(t_us, imu, self._pending_mag, self._pending_baro))
            self._pending_mag = self._pending_baro = None
        elif stream == "gps":
            (_, lat, lon, alt, vel, gs, cog, eph, epv, fix, sats) = values
            gps = self._Gps(t_us, float(lat), float(lon), float(alt), np.asarray(vel, dtype=float),
                            float(gs), float(cog), float(eph), float(epv), int(fix), int(sats))
            self._put(t_us, self._codec.pack_hil_gps(self._t0_us + t_us, gps))

    # Output -------------------------------------------------------------------------------------------

    def flush(self) -> None:
        if not self._buf:
            return
        view = memoryview(bytes(self._buf))
        self._buf = bytearray()
        while view:
            view = view[self._fh.write(view):]

    def _finish(self) -> None:
        try:
            t_end_us = max(self._last_us - self._t0_us, 0)
            for td in self.metadata.get("touchdowns") or ():
                self._statustext(self._mav.MAV_SEVERITY_CRITICAL if td.get("crashed") else
                                 self._mav.MAV_SEVERITY_INFO,
                                 f"mavsitl touchdown t={float(td['t_s']):.3f} "
                                 f"speed={float(td['speed_m_s']):.2f}"
                                 + (" crashed" if td.get("crashed") else ""), t_end_us)
            # The last frame: what tells a closed log from a killed run's cut on a frame boundary.
            self._statustext(self._mav.MAV_SEVERITY_INFO, f"{END_TEXT} rows={self._n}", t_end_us)
            self.flush()
        finally:
            self._fh.close()
