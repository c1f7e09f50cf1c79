"""Control allocation: a body wrench to rotor speeds through the pseudo-inverse of A, then to u.

System input:  wrench (T_N thrust up along −z FRD, τ_frd_N_m about F, R, D).
System output: normalized motor commands u ∈ [0, 1] per autopilot output channel (PX4 order), and
               what of the demand could not be given (PX4's control_allocator_status): a code and,
               per axis, the unallocated wrench (demand − what A·Ω² delivers), whose signs are the
               saturation flags the rate controller's anti-windup reads on the next tick.
Parameters:    the airframe's actuation matrix A (4×n, FRD; ``[T, τ] = A·Ω²``), Ω_max, the motor model
               of the model level, the channel→rotor map.

Saturation: the squared rotor speeds Ω² = A⁺·[T, τx, τy, τz] must stay in [Ω_min², Ω_max²]. The
wrench is split into thrust, roll/pitch and yaw parts, each a vector in Ω² space, and reduced in
this order of priority: first the yaw part is scaled down (yaw is given up first); if thrust plus
roll/pitch alone do not fit, the collective is shifted (the smallest thrust change that fits the
roll/pitch spread); only if the spread itself is wider than the rotors' range is roll/pitch scaled.

A failed motor (:meth:`Allocator.set_failed_rotors`, PX4's CA_FAILURE_MODE 1) is taken out of A and the
rest is allocated as above through the pseudo-inverse of what is left; it gets u = 0. The allocator takes
any set; the autopilot applies PX4's policy and gives it at most one motor: the first failure, and only
if it failed alone (PX4's REMOVE_FIRST_FAILING_MOTOR).

Motor model: MavFull drives voltages, so u = v/v_max with v the stationary voltage of eq. (31) for
the wanted Ω (``airframe.stationary_voltage``) as a feed-forward; MavSimple and MavBase take
u = Ω/Ω_max (the vehicle maps u back the same way).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from mavsitl.physics.airframe import Airframe

LEVEL_CODES = {"base": 0, "simple": 1, "full": 2}


@njit(cache=True)
def _interval_scale(base, d, lo, hi):
    """The largest s ∈ [0, 1] with lo ≤ base + s·d ≤ hi elementwise (base itself feasible)."""
    s = 1.0
    for i in range(base.shape[0]):
        if d[i] > 1e-300:
            lim = (hi - base[i]) / d[i]
            if lim < s:
                s = lim
        elif d[i] < -1e-300:
            lim = (lo - base[i]) / d[i]
            if lim < s:
                s = lim
    return 0.0 if s < 0.0 else s


@njit(cache=True)
def allocate(wrench, pinv, om2_min, om2_max, om2_out):
    """Ω² for the wrench with yaw given up first; returns a saturation code.

    Codes: 0 none, 1 yaw reduced, 2 collective shifted (and yaw dropped), 3 roll/pitch reduced.
    """
    n = pinv.shape[0]
    t = np.empty(n)
    rp = np.empty(n)
    yw = np.empty(n)
    for i in range(n):
        t[i] = pinv[i, 0] * wrench[0]
        rp[i] = pinv[i, 1] * wrench[1] + pinv[i, 2] * wrench[2]
        yw[i] = pinv[i, 3] * wrench[3]
    base = t + rp
    feasible = True
    for i in range(n):
        if base[i] < om2_min - 1e-12 or base[i] > om2_max + 1e-12:
            feasible = False
            break
    code = 0
    if feasible:
        s = _interval_scale(base, yw, om2_min, om2_max)
        if s < 1.0:
            code = 1
        for i in range(n):
            om2_out[i] = base[i] + s * yw[i]
        return code
    # Thrust + roll/pitch do not fit: find the collective k·c (c = A⁺ e_T, one N of thrust) closest
    # to the demand with every rotor in range.
    k_lo = -1e300
    k_hi = 1e300
    for i in range(n):
        c = pinv[i, 0]
        if c > 1e-300:
            lo = (om2_min - rp[i]) / c
            hi = (om2_max - rp[i]) / c
        elif c < -1e-300:
            lo = (om2_max - rp[i]) / c
            hi = (om2_min - rp[i]) / c
        else:
            continue
        if lo > k_lo:
            k_lo = lo
        if hi < k_hi:
            k_hi = hi
    if k_lo <= k_hi:
        k = min(max(wrench[0], k_lo), k_hi)
        for i in range(n):
            om2_out[i] = pinv[i, 0] * k + rp[i]
        # With the collective at its limit there may still be room for some yaw.
        s = _interval_scale(om2_out.copy(), yw, om2_min, om2_max)
        for i in range(n):
            om2_out[i] += s * yw[i]
        return 2
    # The roll/pitch spread alone exceeds the rotors' range: scale it (bisection on the fraction).
    lo_r = 0.0
    hi_r = 1.0
    k_best = wrench[0]
    for _ in range(40):
        r = 0.5 * (lo_r + hi_r)
        k_lo = -1e300
        k_hi = 1e300
        for i in range(n):
            c = pinv[i, 0]
            if c > 1e-300:
                lo = (om2_min - r * rp[i]) / c
                hi = (om2_max - r * rp[i]) / c
                if lo > k_lo:
                    k_lo = lo
                if hi < k_hi:
                    k_hi = hi
        if k_lo <= k_hi:
            lo_r = r
            k_best = min(max(wrench[0], k_lo), k_hi)
        else:
            hi_r = r
    for i in range(n):
        v = pinv[i, 0] * k_best + lo_r * rp[i]
        om2_out[i] = min(max(v, om2_min), om2_max)
    return 3


@njit(cache=True)
def unallocated_wrench(wrench, A, om2, code, scale, out):
    """out = demand − A·Ω² per axis (T, τx, τy, τz), zeroed below 1e-9 of the axis's full scale.

    Code 0 means the demand was met exactly: zeros without arithmetic, so the rounding of A·A⁺ can
    never raise a flag where nothing saturated.
    """
    for k in range(4):
        out[k] = 0.0
    if code == 0:
        return
    n = om2.shape[0]
    for k in range(4):
        got = 0.0
        for i in range(n):
            got += A[k, i] * om2[i]
        d = wrench[k] - got
        if abs(d) > 1e-9 * scale[k]:
            out[k] = d


@njit(cache=True)
def omega_to_commands(om2, level, ke, r_d_over_km, vmax, om_max, chan, u_out):
    """Rotor Ω² (rotor order) → u per output channel (PX4 order)."""
    n = om2.shape[0]
    for c in range(n):
        rotor = chan[c]
        om = np.sqrt(om2[rotor]) if om2[rotor] > 0.0 else 0.0
        if level == 2:
            u = (ke * om + r_d_over_km * om * om) / vmax
        else:
            u = om / om_max
        u_out[c] = min(max(u, 0.0), 1.0)


class Allocator:
    """Wrench → motor commands for one airframe at one model level."""

    def __init__(
        self, airframe: Airframe, level: str | None = None, *, min_speed_fraction: float = 0.1
    ) -> None:
        level = level or airframe.model
        if level not in LEVEL_CODES:
            raise ValueError(f"unknown model level {level!r} (expected one of {', '.join(LEVEL_CODES)})")
        self.airframe = airframe
        self.level = level
        self.n = airframe.n_rotors
        self.A = airframe.actuation_matrix
        self.pinv = np.ascontiguousarray(np.linalg.pinv(self.A))
        self.omega_max_rad_s = float(airframe.max_rotor_speed_rad_s)
        self.om2_max = self.omega_max_rad_s**2
        self.om2_min = (min_speed_fraction * self.omega_max_rad_s) ** 2
        m = airframe.motor
        self._level_code = LEVEL_CODES[level]
        self._ke = m.back_emf_constant_V_s_rad
        self._rdkm = m.resistance_ohm * airframe.drag_coeff_N_m_s2 / m.torque_constant_N_m_A
        self._vmax = m.max_voltage_V
        self.chan = np.ascontiguousarray(airframe.channel_map.astype(np.int64))
        self.max_thrust_N = float(self.A[0].sum() * self.om2_max)
        # Full scale per axis: every rotor at Ω_max for thrust; half of them at Ω_max, half stopped,
        # for a torque (the mixer's normalized ±1, as PX4 scales torque).
        self.full_scale = np.ascontiguousarray(np.abs(self.A).sum(axis=1) * self.om2_max)
        self.full_scale[1:] *= 0.5
        self._A = np.ascontiguousarray(self.A, dtype=float)
        self._om2 = np.zeros(self.n)
        self.last_code = 0
        # Demand − delivered (T_N, τ_frd_N_m) of the last call: > 0 the axis is saturated upwards.
        self.unallocated = np.zeros(4)
        self.failed_rotors: tuple[int, ...] = ()
        self._set_active(np.arange(self.n))

    def _set_active(self, active: np.ndarray) -> None:
        self._active = np.ascontiguousarray(active, dtype=np.int64)
        A_act = np.ascontiguousarray(self._A[:, self._active])
        self._A_act = A_act
        # Thrust and roll/pitch from the pseudo-inverse of their three rows alone, yaw on top of the yaw
        # torque that leaves: the rotors left may give a pure thrust only with some yaw torque (a PNPNPN
        # hexa without one motor balances yaw only at the edge of its range), and the full pseudo-inverse
        # then asks for negative thrust of the opposite rotor and roll/pitch is what gets cut. Priority
        # stays yaw last. For the healthy symmetric presets both inverses give the same Ω².
        pinv3 = np.linalg.pinv(A_act[0:3])
        pinv4 = np.linalg.pinv(A_act)
        self._pinv_act = np.ascontiguousarray(np.column_stack([pinv3, pinv4[:, 3]]))
        self._yaw_of_trp = A_act[3] @ pinv3  # the yaw torque of the thrust/roll/pitch part, per unit
        self._w_act = np.zeros(4)
        self._om2_act = np.zeros(len(self._active))

    def set_failed_rotors(self, rotors) -> None:
        """Allocate without these rotors (indices in rotor order): the effectiveness matrix loses their
        columns and is inverted again, and their commands are 0 (a dead motor's ESC gets nothing). An
        empty set restores the healthy allocation. PX4's CA_FAILURE_MODE 1 removes one motor only (the
        first failure, if alone); that policy is the autopilot's, this takes any set of rotors."""
        failed = tuple(sorted({int(r) for r in rotors}))
        if any(not 0 <= r < self.n for r in failed):
            raise ValueError(f"set_failed_rotors: rotor indices are 0..{self.n - 1}, got {failed}")
        if len(failed) >= self.n:
            raise ValueError("set_failed_rotors: at least one rotor must remain")
        self.failed_rotors = failed
        self._om2[:] = 0.0
        self._set_active(np.array([r for r in range(self.n) if r not in failed], dtype=np.int64))

    def wrench_to_commands(self, wrench: np.ndarray, u_out: np.ndarray | None = None) -> np.ndarray:
        """u per output channel for wrench = (T_N, τx, τy, τz) (FRD, N and N·m)."""
        u = np.zeros(self.n) if u_out is None else u_out
        w = np.asarray(wrench, dtype=float)
        if self.failed_rotors:
            om2_act = self._om2_act
            wa = self._w_act
            wa[0:3] = w[0:3]
            wa[3] = w[3] - float(self._yaw_of_trp @ w[0:3])
            self.last_code = allocate(wa, self._pinv_act, self.om2_min, self.om2_max, om2_act)
            unallocated_wrench(w, self._A_act, om2_act, self.last_code, self.full_scale, self.unallocated)
            self._om2[self._active] = om2_act
        else:
            self.last_code = allocate(w, self.pinv, self.om2_min, self.om2_max, self._om2)
            unallocated_wrench(w, self._A, self._om2, self.last_code, self.full_scale, self.unallocated)
        omega_to_commands(
            self._om2, self._level_code, self._ke, self._rdkm, self._vmax, self.omega_max_rad_s, self.chan, u
        )
        return u

    def commands_for_omega(self, omega_rotor_rad_s: np.ndarray) -> np.ndarray:
        """u per output channel that holds the given rotor speeds (rotor order) in steady state."""
        u = np.zeros(self.n)
        om = np.asarray(omega_rotor_rad_s, dtype=float)
        omega_to_commands(
            om * om, self._level_code, self._ke, self._rdkm, self._vmax, self.omega_max_rad_s, self.chan, u
        )
        return u
