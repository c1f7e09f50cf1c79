"""The navigator's trajectories: straight legs with a trapezoidal speed profile, and the corners of
waypoints flown through (PX4's corner-speed rule), planned back from the corners ahead.

Pure geometry and kinematics on NED 3-vectors (m, m/s, m/s²); each :class:`Segment` fills the
controller's trajectory setpoint (mavsitl.autopilot.control S_*) one tick at a time.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from mavsitl.autopilot import control as C


def _clip(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x

# The fraction of MPC_ACC_HOR a corner's arc is flown at (centripetal). PX4 plans its corner speed with
# MPC_XY_TRAJ_P·MPC_ACC_HOR (0.5 by default: PositionSmoothing's max_acc_xy_radius_scale) and then turns
# on its jerk-limited trajectory at up to MPC_ACC_HOR, speeding up towards the next waypoint while it
# turns. A circle flown at constant speed has no such speeding up: at half the acceleration it took
# longer through a 2 m corner than a stop and a start (1.73 s against 1.67 s at 5 m/s), PX4's turn
# being quicker than either. So the arc is planned and flown at MPC_ACC_HOR itself, the limit the
# trajectory keeps to everywhere else.
CORNER_ACC_SCALE = 1.0
# Below this corner speed a waypoint is stopped at rather than flown through: a near reversal, whose
# arc would be a point turned about at an unbounded acceleration.
MIN_CORNER_SPEED_M_S = 0.5


def dir_limits(
    u: np.ndarray, v_xy: float, v_up: float, v_dn: float, acc_xy: float, acc_z: float
) -> tuple[float, float]:
    """(speed, acceleration) limits along the unit direction u, within the horizontal and vertical ones."""
    h = math.hypot(u[0], u[1])
    vz = u[2]
    vmax = math.inf
    amax = math.inf
    if h > 1e-9:
        vmax = min(vmax, v_xy / h)
        amax = min(amax, acc_xy / h)
    if vz < -1e-9:
        vmax = min(vmax, v_up / -vz)
    elif vz > 1e-9:
        vmax = min(vmax, v_dn / vz)
    if abs(vz) > 1e-9:
        amax = min(amax, acc_z / abs(vz))
    return (vmax if math.isfinite(vmax) else 1.0), (amax if math.isfinite(amax) else 1.0)


def arc_acc(u1: np.ndarray, u2: np.ndarray, acc_xy: float, acc_z: float) -> float:
    """The centripetal acceleration an arc from direction u1 to u2 may be flown at: the least, along the
    arc, of the per-direction limit of its normal (acc_xy over its horizontal part, acc_z over its
    vertical part, as the straight legs), times CORNER_ACC_SCALE.

    The normal turns in the arc's plane, n(φ) = cos φ·n0 − sin φ·u1, so its vertical part is a sinusoid
    in φ; the limit, min(acc_xy/|n_h|, acc_z/|n_z|), rises then falls with |n_z|, so its least is at
    the least or the greatest |n_z| on the arc: at an end, at a zero crossing or at the sinusoid's peak.
    """
    n0 = u2 - float(np.dot(u1, u2)) * u1
    nn = float(np.linalg.norm(n0))
    if nn < 1e-9:
        return CORNER_ACC_SCALE * acc_xy
    n0 = n0 / nn
    theta = math.acos(_clip(float(np.dot(u1, u2)), -1.0, 1.0))
    za, zb = float(n0[2]), -float(u1[2])  # n_z(φ) = za·cos φ + zb·sin φ
    zs = [abs(za), abs(za * math.cos(theta) + zb * math.sin(theta))]
    for phi in (math.atan2(zb, za), math.atan2(-za, zb)):  # the peak and the zero crossing
        for ph in (phi % math.pi, phi % math.pi + math.pi):
            if ph <= theta:
                zs.append(abs(za * math.cos(ph) + zb * math.sin(ph)))
    amax = math.inf
    for z in (min(zs), max(zs)):
        h = math.sqrt(max(0.0, 1.0 - z * z))
        if h > 1e-9:
            amax = min(amax, acc_xy / h)
        if z > 1e-9:
            amax = min(amax, acc_z / z)
    return CORNER_ACC_SCALE * amax


def plan_path(
    a: np.ndarray,
    pts: Sequence[np.ndarray],
    acc_rads: Sequence[float],
    v_xy: float,
    v_up: float,
    v_dn: float,
    acc_xy: float,
    acc_z: float,
) -> tuple[float, float, float] | None:
    """(d, speed, centripetal acceleration) of the corner at pts[0], flown from ``a`` through pts[1:] (the
    last one stopped at), or None when pts[0] is stopped at.

    Each corner as :class:`Segment` plans it alone (d = the acceptance radius or half a leg, its leg
    starting where the previous arc ends; PX4's corner speed at the arc's acceleration), then lowered
    backwards so that every straight part can brake from the speed of the corner before it to the
    speed of the one after it at the leg's acceleration: v_k ≤ sqrt(v_k+1² + 2·a·straight). PX4's
    PositionSmoothing looks ahead the same way (its speed at the waypoint is also bounded by what the
    next leg can brake to, TrajMath computeMaxSpeedFromDistance); without it a short leg after a
    straight-on waypoint was entered at cruise and its arc flown at 19 m/s².
    """
    n = len(pts)
    geo: list[tuple[float, float, float] | None] = []
    s = np.asarray(a, dtype=float)
    for k in range(n - 1):
        b, c = np.asarray(pts[k], dtype=float), np.asarray(pts[k + 1], dtype=float)
        vin, vout = b - s, c - b
        full, lout = float(np.linalg.norm(vin)), float(np.linalg.norm(vout))
        if full <= 1e-6 or lout <= 1e-6:
            geo.append(None)
            s = b
            continue
        u1, u2 = vin / full, vout / lout
        # Half of either leg at most: the next corner's arc starts no earlier than this one's ends.
        d = min(acc_rads[k], 0.5 * full, 0.5 * lout)
        theta = math.acos(_clip(float(np.dot(u1, u2)), -1.0, 1.0))
        lim = (v_xy, v_up, v_dn, acc_xy, acc_z)
        v = min(dir_limits(u1, *lim)[0], dir_limits(u2, *lim)[0])
        a_c = arc_acc(u1, u2, acc_xy, acc_z)
        if theta >= 1e-3:
            v = min(v, math.sqrt(a_c * d / math.tan(0.5 * theta)))
        if v < MIN_CORNER_SPEED_M_S or d <= 1e-3:
            geo.append(None)
            s = b
            continue
        geo.append((d, v, a_c))
        s = b + d * u2
    v_next = d_next = 0.0
    first = None
    for k in range(n - 2, -1, -1):
        g = geo[k]
        if g is None:
            v_next = d_next = 0.0
            first = None
            continue
        d, v, a_c = g
        out = np.asarray(pts[k + 1], dtype=float) - np.asarray(pts[k], dtype=float)
        lout = float(np.linalg.norm(out))
        a_leg = dir_limits(out / lout, v_xy, v_up, v_dn, acc_xy, acc_z)[1]
        v = min(v, math.sqrt(v_next * v_next + 2.0 * a_leg * max(lout - d - d_next, 0.0)))
        if v < MIN_CORNER_SPEED_M_S:
            v_next = d_next = 0.0
            first = None
            continue
        v_next, d_next = v, d
        first = (d, v, a_c)
    return first


class Corner:
    """The turn at a waypoint flown through: a circular arc tangent to the leg in (at p1) and the leg out
    (at p2), each ``d`` from the waypoint, d = the acceptance radius (or half a short leg).

    PX4's corner speed (TrajMath computeMaxSpeedInWaypoint) is v = sqrt(a·d·tan(α/2)), α the angle between
    the legs at the waypoint, a the corner's acceleration (CORNER_ACC_SCALE·MPC_ACC_HOR; PX4 plans with
    MPC_XY_TRAJ_P·MPC_ACC_HOR, see CORNER_ACC_SCALE): exactly the speed of the circle tangent to
    both legs at d from the waypoint flown at centripetal acceleration a, R = d / tan(θ/2) with θ = π − α
    the turn. So the arc is that circle: the setpoint comes no closer than R·(1/cos(θ/2) − 1) = d·tan(θ/4)
    to the waypoint (0.41 d at 90°), inside the acceptance radius, at a bounded acceleration v²/R ≤ a.
    """

    __slots__ = ("center", "closest", "e1", "e2", "length", "p1", "p2", "radius", "speed", "to", "u2")

    def __init__(self, b: np.ndarray, u1: np.ndarray, u2: np.ndarray, d: float, speed: float, to: np.ndarray,
                 wp: np.ndarray | None = None):
        """``wp``: the waypoint the arc turns at, when not ``b`` (a wider arc's): :attr:`closest` is the
        arc length at the point of the arc closest to it."""
        self.to = to
        self.u2 = u2
        self.speed = speed
        self.p1 = b - d * u1
        self.p2 = b + d * u2
        theta = math.acos(_clip(float(np.dot(u1, u2)), -1.0, 1.0))
        n = u2 - u1
        nn = float(np.linalg.norm(n))
        if theta < 1e-3 or nn < 1e-9:
            # Straight on: the "arc" is the straight p1 → p2 through the waypoint at the corner speed.
            self.radius = math.inf
            self.length = 2.0 * d
            self.center = b.copy()
            self.e1 = np.zeros(3)
            self.e2 = u1.copy()
            self.p2 = self.p1 + self.length * u1
            w = b if wp is None else wp
            self.closest = _clip(float(np.dot(w - self.p1, u1)), 0.0, self.length)
            return
        self.radius = d / math.tan(0.5 * theta)
        self.center = b + n / nn * (self.radius / math.cos(0.5 * theta))
        self.e1 = (self.p1 - self.center) / self.radius
        self.e2 = u1.copy()
        self.length = self.radius * theta
        # The arc's point closest to the waypoint: its middle on the arc planned (the waypoint on the
        # bisector), much earlier on a wider arc started where the planned one starts.
        if wp is None:
            self.closest = 0.5 * self.length
        else:
            rel = np.asarray(wp, dtype=float) - self.center
            phi = math.atan2(float(np.dot(rel, self.e2)), float(np.dot(rel, self.e1)))
            self.closest = self.radius * _clip(phi, 0.0, theta)

    def shift(self, delta: np.ndarray) -> None:
        """Move the arc by ``delta`` (an estimator reset's step); where it turns onto (``to``) stays."""
        self.p1 = self.p1 + delta
        self.p2 = self.p2 + delta
        self.center = self.center + delta


class Segment:
    """A straight line A → B flown with a trapezoidal speed profile (speed and acceleration limits).

    A waypoint flown through (``corner_to``: the next leg's end) ends the straight part short of B with
    the corner speed and turns onto the next leg on the :class:`Corner` arc; a :attr:`successor` (the
    next leg, chained by the mission at the reach) takes over at the arc's end with the same position and
    velocity. Without one by then the setpoint runs on along the next leg and brakes to a stop at
    acc_xy, so that a flythrough nobody continues ends still and smooth.
    """

    def __init__(
        self,
        a: np.ndarray,
        b: np.ndarray,
        *,
        v_xy: float,
        v_up: float,
        v_dn: float,
        acc_xy: float,
        acc_z: float,
        v0: float = 0.0,
        corner_to: np.ndarray | None = None,
        acc_rad_m: float = 0.0,
        ahead: Sequence[tuple[np.ndarray, float]] = (),
    ) -> None:
        self.a = np.array(a, dtype=float)
        self.b = np.array(b, dtype=float)
        d = self.b - self.a
        full = float(np.linalg.norm(d))
        self.dir = d / full if full > 1e-6 else np.zeros(3)
        self.vmax, self.amax = dir_limits(self.dir, v_xy, v_up, v_dn, acc_xy, acc_z)
        self.corner: Corner | None = None
        self.successor: Segment | None = None
        self.left_over_s = 0.0  # time past the handover to the successor, in the tick it happened
        self.v_end = 0.0
        self._amax_out_init = acc_xy
        self.corner_acc = CORNER_ACC_SCALE * acc_xy
        # What the corner was planned from, for a restart towards the same waypoint (estimator reset).
        self.plan = (corner_to, acc_rad_m, tuple(ahead))
        if corner_to is not None and full > 1e-6:
            to = np.asarray(corner_to, dtype=float)
            if not ahead or float(np.max(np.abs(np.asarray(ahead[0][0], dtype=float) - to))) > 1e-9:
                ahead = ((to, 0.0),)  # only the next leg's end is known: stopped at there
            self._plan_corner(to, v_xy, v_up, v_dn, acc_xy, acc_z, acc_rad_m, ahead)
        self.length = full if self.corner is None else float(np.dot(self.corner.p1 - self.a, self.dir))
        self.s = 0.0
        # Not clipped to vmax: entered faster (a DO_CHANGE_SPEED between waypoints flown through, the
        # arc's speed above the new cruise) the profile brakes to vmax at amax, no step in one tick.
        self.sd = max(v0, 0.0)
        self.done = self.length <= 1e-6 and self.corner is None
        self.exited = False  # the corner's arc is behind: the setpoint is on the next leg
        self._piece = 0  # 0 straight, 1 arc, 2 on the next leg (run-out)
        self._v = 0.0  # speed on the arc and the run-out
        self._sigma = 0.0  # arc length flown
        self._out = 0.0  # distance run out along the next leg
        self._amax_out = acc_xy
        # Floats for step(), every tick: scalar products instead of numpy's on 3-vectors (the same numbers).
        self._a3 = tuple(self.a.tolist())
        self._dir3 = tuple(self.dir.tolist())

    def _plan_corner(self, c, v_xy, v_up, v_dn, acc_xy, acc_z, acc_rad_m, ahead) -> None:
        plan = plan_path(self.a, [self.b, *(q for q, _ in ahead)], [acc_rad_m, *(r for _, r in ahead)],
                          v_xy, v_up, v_dn, acc_xy, acc_z)
        if plan is None:
            return
        d, v, a_c = plan
        u2 = (c - self.b) / float(np.linalg.norm(c - self.b))
        self.corner = Corner(self.b, self.dir, u2, d, v, c)
        self.corner_acc = a_c
        self.v_end = v
        self._amax_out_init = dir_limits(u2, v_xy, v_up, v_dn, acc_xy, acc_z)[1]

    def set_speed(self, v_xy: float, v_up: float, v_dn: float) -> None:
        self.vmax = dir_limits(self.dir, v_xy, v_up, v_dn, 1.0, 1.0)[0]
        if self.successor is not None:
            self.successor.set_speed(v_xy, v_up, v_dn)

    @property
    def past_corner_middle(self) -> bool:
        """The setpoint is past the corner arc's closest approach to the waypoint (its middle on the arc
        planned; on a wider arc, entered too fast, much earlier: there the middle is metres away)."""
        return self._piece == 2 or (self._piece == 1 and self._sigma >= self.corner.closest)

    @property
    def on_corner(self) -> bool:
        """The setpoint is on the corner's arc or its run-out along the next leg."""
        return self._piece >= 1 and self.corner is not None

    def shift(self, delta: np.ndarray) -> None:
        """Move the arc and the run-out by ``delta`` (an estimator reset's step, as PX4 shifts its
        setpoints): the speed, the arc length flown and the run-out go on unchanged."""
        if self.corner is not None:
            self.corner.shift(np.asarray(delta, dtype=float))

    def exit_state(self) -> tuple[np.ndarray, float]:
        """Where and how fast (along the next leg) a successor chained now starts."""
        c = self.corner
        if self._piece == 2:
            return c.p2 + self._out * c.u2, self._v
        return c.p2.copy(), (self._v if self._piece == 1 else c.speed)

    def step(self, dt: float, S: np.ndarray) -> None:
        piece = self._piece
        if piece == 0:
            if not self.done:
                # Brake on what will be left after this tick: on what is left now the speed stays a
                # tick's braking above the curve and reaches the end at 0.35 m/s, snapped to rest (or
                # enters a corner's arc too fast); so it ends within two ticks' braking of its end speed.
                rem = self.length - self.s - self.sd * dt
                v_tgt = min(self.vmax, math.sqrt(self.v_end * self.v_end + 2.0 * self.amax * max(rem, 0.0)))
                sd_old = self.sd
                if self.sd < v_tgt:
                    self.sd = min(v_tgt, self.sd + self.amax * dt)
                else:
                    self.sd = max(v_tgt, self.sd - self.amax * dt)
                self.s += 0.5 * (sd_old + self.sd) * dt
                if self.s >= self.length - 1e-4:
                    if self.corner is None:
                        self.s = self.length
                        self.sd = 0.0
                        self.done = True
                    else:
                        # Into the arc with the time this tick has left past the straight part's end.
                        over = self.s - self.length
                        dt = min(dt, over / self.sd) if self.sd > 1e-6 else 0.0
                        self.s = self.length
                        v = self.sd
                        c = self.corner
                        if c.speed < v <= c.speed + self.amax * dt:
                            v = c.speed  # within a tick's braking of it: the arc's own speed
                        elif v > c.speed and c.radius != math.inf:
                            # Too fast for the arc planned (a segment started faster than its straight
                            # part can brake from: after a restart): a wider arc, R = v²/a, tangent to the
                            # leg in here, turning as much, so that the acceleration stays a; it ends
                            # beside the next leg, which the successor then flies to its end.
                            u1 = self.dir
                            theta = math.acos(_clip(float(np.dot(u1, c.u2)), -1.0, 1.0))
                            d = v * v / self.corner_acc * math.tan(0.5 * theta)
                            self.corner = Corner(c.p1 + d * u1, u1, c.u2, d, v, c.to, wp=self.b)
                        self._v = max(v, 1e-3)
                        self._piece = piece = 1
                # The profile's own acceleration: the last tick's snap to the end speed is no feed-forward.
                acc = _clip((self.sd - sd_old) / dt, -self.amax, self.amax) if dt > 0 and piece == 0 else 0.0
            else:
                acc = 0.0
            if piece == 0:
                (a0, a1, a2), (d0, d1, d2) = self._a3, self._dir3
                s, sd = self.s, self.sd
                S[C.S_POS], S[C.S_POS + 1], S[C.S_POS + 2] = a0 + s * d0, a1 + s * d1, a2 + s * d2
                S[C.S_VEL], S[C.S_VEL + 1], S[C.S_VEL + 2] = sd * d0, sd * d1, sd * d2
                S[C.S_ACC], S[C.S_ACC + 1], S[C.S_ACC + 2] = acc * d0, acc * d1, acc * d2
                return
        c = self.corner
        v = self._v
        if piece == 1:
            self._sigma += v * dt
            if self._sigma < c.length and c.radius == math.inf:
                S[C.S_POS : C.S_POS + 3] = c.p1 + self._sigma * c.e2
                S[C.S_VEL : C.S_VEL + 3] = v * c.e2
                S[C.S_ACC : C.S_ACC + 3] = 0.0
                return
            if self._sigma < c.length:
                phi = self._sigma / c.radius
                cp, sp = math.cos(phi), math.sin(phi)
                r = c.radius
                S[C.S_POS : C.S_POS + 3] = c.center + r * (cp * c.e1 + sp * c.e2)
                S[C.S_VEL : C.S_VEL + 3] = v * (cp * c.e2 - sp * c.e1)
                S[C.S_ACC : C.S_ACC + 3] = (-v * v / r) * (cp * c.e1 + sp * c.e2)
                return
            dt = (self._sigma - c.length) / v
            self._sigma = c.length
            self._piece = 2
            self.exited = True
            self._amax_out = self._amax_out_init
        if self.successor is not None:
            self.done = True
            self.left_over_s = dt
            S[C.S_POS : C.S_POS + 3] = c.p2 + self._out * c.u2
            S[C.S_VEL : C.S_VEL + 3] = v * c.u2
            S[C.S_ACC : C.S_ACC + 3] = 0.0
            return
        if self.done:
            acc = 0.0
        else:
            v_new = max(0.0, v - self._amax_out * dt)
            self._out += 0.5 * (v + v_new) * dt
            acc = (v_new - v) / dt if dt > 0 else 0.0
            self._v = v = v_new
            if v <= 0.0:
                self.done = True
                self.b = c.p2 + self._out * c.u2
        S[C.S_POS : C.S_POS + 3] = c.p2 + self._out * c.u2
        S[C.S_VEL : C.S_VEL + 3] = v * c.u2
        S[C.S_ACC : C.S_ACC + 3] = acc * c.u2
