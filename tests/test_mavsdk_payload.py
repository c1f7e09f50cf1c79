"""MAVSDK's own mission items with camera and gimbal actions, flown by the built-in autopilot.

MAVSDK (libmavsdk in-process, ``mavsdk`` 4.x) turns ``MissionItem.camera_action`` and
``gimbal_pitch_deg`` into the items PX4 takes (gimbal manager configure + pitch/yaw, image capture,
trigger distance); mavsitl must accept the whole plan (it refused it before), download it identically
and act on the items where they are flown: a photo within the acceptance radius of its waypoint, photos
every ``camera_photo_distance_m`` on the leg that starts them, the gimbal's pitch as asked.
"""

from __future__ import annotations

import contextlib
import math

import numpy as np
import pytest
from test_mavsdk import NativeClient, Vehicle, _wait

PHOTO_DIST_M = 5.0
ACC_RAD_M = 1.0


def test_mavsdk_camera_and_gimbal_mission_is_accepted_downloaded_and_acted_on():
    pytest.importorskip("mavsdk", reason="MAVSDK-Python 4.x (pip install mavsdk) not installed")
    from mavsdk.plugins.mission import MissionItem, MissionPlan

    with contextlib.closing(Vehicle()) as v:
        v.loop.start()
        with contextlib.closing(NativeClient(v.client_port)) as c:
            _wait(v, c, lambda: v.sim.autopilot.status.prearm_ok, 40.0, "armable")
            CA = MissionItem.CameraAction
            ne = [(0.0, 0.0), (20.0, 0.0), (20.0, 20.0), (0.0, 20.0)]
            actions = [
                dict(gimbal_pitch_deg=-45.0, gimbal_yaw_deg=0.0, camera_action=CA.TAKE_PHOTO),
                dict(camera_action=CA.START_PHOTO_DISTANCE, camera_photo_distance_m=PHOTO_DIST_M),
                dict(camera_action=CA.STOP_PHOTO_DISTANCE),
                dict(gimbal_pitch_deg=-90.0, gimbal_yaw_deg=0.0),
            ]
            items = []
            for (n, e), act in zip(ne, actions, strict=True):
                lat, lon, _ = v.frame.to_geodetic(n, e, 0.0)
                base = dict(latitude_deg=lat, longitude_deg=lon, relative_altitude_m=10.0, speed_m_s=4.0,
                            is_fly_through=False, loiter_time_s=1.0, acceptance_radius_m=ACC_RAD_M,
                            yaw_deg=float("nan"), camera_photo_interval_s=float("nan"),
                            vehicle_action=MissionItem.VehicleAction.NONE)
                base.update(dict(gimbal_pitch_deg=float("nan"), gimbal_yaw_deg=float("nan"),
                                 camera_action=CA.NONE, camera_photo_distance_m=float("nan")))
                base.update(act)
                items.append(MissionItem(**base))
            c.mission.upload_mission(MissionPlan(items))  # raises unless MISSION_ACCEPTED
            down = c.mission.download_mission().mission_items
            assert [i.camera_action for i in down] == [a.get("camera_action", CA.NONE) for a in actions]
            pitch = [round(i.gimbal_pitch_deg, 3) if math.isfinite(i.gimbal_pitch_deg) else None
                     for i in down]
            assert pitch == [-45.0, None, None, -90.0]
            c.arm()
            c.start_mission()
            _wait(v, c, lambda: c.mission_finished(), 120.0, "mission finished")
            pl = v.sim.autopilot.payload
            wp = [np.array(p) for p in ne]
            alt0 = v.sim.home.alt_msl_m
            shots = [np.array(v.frame.to_ned(t.lat_deg, t.lon_deg, alt0)[:2]) for t in pl.triggers]
            assert shots, "no photo taken"
            # The single photo at wp0 (acted on when the waypoint is reached: within its radius, + the
            # estimator's 1 m), then distance photos from wp1 to wp2 every PHOTO_DIST_M along the leg.
            assert np.linalg.norm(shots[0] - wp[0]) <= ACC_RAD_M + 1.0
            leg = shots[1:]
            assert len(leg) == pytest.approx(20.0 / PHOTO_DIST_M, abs=1)
            steps = [float(np.linalg.norm(b - a)) for a, b in zip(leg, leg[1:], strict=False)]
            # 0.5 m: the estimate's step between two checks at 4 m/s, and its noise.
            assert steps and all(abs(s - PHOTO_DIST_M) < 0.5 for s in steps), steps
            assert all(abs(p[0] - 20.0) < 1.5 and -1.5 < p[1] < 21.5 for p in leg)  # on the wp1 → wp2 leg
            assert pl.mount_pitch_deg == pytest.approx(-90.0, abs=1e-6)
            skipped = [t for t in c.texts if "skipped" in t]
            assert skipped == [], skipped  # every item MAVSDK makes for these actions is acted on
            # loiter_time_s is a NAV_DELAY after each waypoint (MAVSDK): the vehicle stops there for 1 s,
            # where a waypoint with no hold would be flown through (corner speed >= 1.7 m/s here).
            track = [(t, p) for t, p, armed in list(v.track) if armed and -p[2] > 8.0]  # in the air
            for n, e in ne:
                still = [t1 for (t0, p0), (t1, p1) in zip(track, track[1:], strict=False)
                         if np.hypot(p1[0] - n, p1[1] - e) < 1.5
                         and np.linalg.norm(p1 - p0) / (t1 - t0) < 0.3]
                assert still and max(still) - min(still) >= 0.9, (n, e)  # 1 s, sampled at 10 Hz
