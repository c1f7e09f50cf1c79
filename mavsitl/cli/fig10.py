"""The paper's Section 4 experiment (Fig. 10): altitude and attitude PD control of the Pelican.

The paper: "A simple altitude and attitude control system ... the system states have been stabilized
within 1 second and only very minor overshoots are present in the altitude z and the pitch θ ...
only a minor loss in altitude during the challenging reference orientation maneuver." The paper
does not list its references or gains; mavsitl's version:

- the ``pelican`` preset (MavFull) in hover at 2 m (z = −2 m NED, rotors at Ω_0), ground truth;
- t = 0.5 s: altitude reference step to 3 m (z_ref = −3 m);
- t = 3.5 s: steps of φ_ref = 10°, θ_ref = 10°, ψ_ref = 20°;
- the controller: :class:`~mavsitl.autopilot.control.Fig10Controller`, PD on z and on φ, θ, ψ
  directly, gains from m, J and the motor lag; 250 Hz control, 1 kHz physics.

Metrics per channel: the 2 % settling time (the last instant the state is outside ±2 % of the step
around the reference, measured from the step), the overshoot in % of the step, and the altitude
loss during the attitude step (max of z − z_ref after 3.5 s, NED: positive = below the reference).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from pathlib import Path

import numpy as np

Z0_M = -2.0
Z_STEP_M = -1.0
T_Z_STEP_S = 0.5
T_ATT_STEP_S = 3.5
ATT_STEP_DEG = (10.0, 10.0, 20.0)
T_END_S = 6.5


@dataclasses.dataclass(frozen=True, slots=True)
class Fig10Result:
    t_s: np.ndarray
    z_m: np.ndarray  # NED z
    euler_rad: np.ndarray  # (N, 3) roll, pitch, yaw
    ref: np.ndarray  # (N, 4): z_ref, φ_ref, θ_ref, ψ_ref
    settling_s: dict[str, float]
    overshoot_pct: dict[str, float]
    altitude_loss_m: float

    def summary(self) -> str:
        lines = ["Fig. 10 (pelican, PD on z and on the Euler angles):"]
        for k in ("z", "roll", "pitch", "yaw"):
            ts, os_pct = self.settling_s[k], self.overshoot_pct[k]
            lines.append(f"  {k:<5} settling (2 %) {ts:.3f} s   overshoot {os_pct:.2f} %")
        lines.append(f"  altitude loss during the attitude step {self.altitude_loss_m:.4f} m")
        return "\n".join(lines)


def _step_metrics(t, x, t_step, t_end, start, target) -> tuple[float, float]:
    m = (t >= t_step) & (t < t_end)
    tt, xx = t[m] - t_step, x[m]
    amp = target - start
    outside = np.abs(xx - target) > 0.02 * abs(amp)
    if outside.any():
        last = np.nonzero(outside)[0][-1]
        # Still outside the band at the window's end (an airframe that cannot follow): never settled.
        settling = float(tt[last + 1]) if last + 1 < len(tt) else math.inf
    else:
        settling = 0.0
    overshoot = max(0.0, float(np.max((xx - start) / amp) - 1.0)) * 100.0
    return settling, overshoot


def run_fig10(airframe: str = "pelican", level: str | None = None) -> Fig10Result:
    from mavsitl.autopilot.control import Fig10Controller
    from mavsitl.frames import euler_from_quat
    from mavsitl.physics.airframe import load_airframe
    from mavsitl.physics.model import Vehicle

    af = load_airframe(airframe)
    veh = Vehicle(af, level=level)
    veh.reset(p_ned_m=(0.0, 0.0, Z0_M), omega_rad_s=af.hover_rotor_speed_rad_s)
    ctl = Fig10Controller(af, level)
    att = np.radians(ATT_STEP_DEG)
    n = int(round(T_END_S / 0.004))
    t = np.zeros(n)
    z = np.zeros(n)
    eul = np.zeros((n, 3))
    refs = np.zeros((n, 4))
    ref = np.array([Z0_M, 0.0, 0.0, 0.0])
    for k in range(n):
        tk = k * 0.004
        ref[0] = Z0_M + (Z_STEP_M if tk >= T_Z_STEP_S else 0.0)
        ref[1:] = att if tk >= T_ATT_STEP_S else 0.0
        e = euler_from_quat(veh.q_nb_wxyz)
        veh.set_motor_commands(ctl.update(veh.p_ned_m[2], veh.v_ned_m_s[2], e, veh.w_frd_rad_s, ref))
        veh.step(4)
        t[k] = veh.t_us * 1e-6
        z[k] = veh.p_ned_m[2]
        eul[k] = euler_from_quat(veh.q_nb_wxyz)
        refs[k] = ref
    settling, overshoot = {}, {}
    settling["z"], overshoot["z"] = _step_metrics(t, z, T_Z_STEP_S, T_ATT_STEP_S, Z0_M, Z0_M + Z_STEP_M)
    for i, name in enumerate(("roll", "pitch", "yaw")):
        settling[name], overshoot[name] = _step_metrics(t, eul[:, i], T_ATT_STEP_S, T_END_S, 0.0, att[i])
    after = t >= T_ATT_STEP_S
    loss = max(0.0, float(np.max(z[after] - (Z0_M + Z_STEP_M))))
    return Fig10Result(t, z, eul, refs, settling, overshoot, loss)


def write_png(result: Fig10Result, path: str | Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(4, 1, figsize=(7, 9), sharex=True)
    axes[0].plot(result.t_s, -result.z_m, label="altitude −z")
    axes[0].plot(result.t_s, -result.ref[:, 0], "--", label="reference")
    axes[0].set_ylabel("altitude (m)")
    for i, name in enumerate(("φ roll", "θ pitch", "ψ yaw")):
        ax = axes[i + 1]
        ax.plot(result.t_s, np.degrees(result.euler_rad[:, i]), label=name)
        ax.plot(result.t_s, np.degrees(result.ref[:, i + 1]), "--", label="reference")
        ax.set_ylabel(f"{name} (deg)")
    for ax in axes:
        ax.grid(True, alpha=0.3)
        ax.legend(loc="lower right", fontsize=8)
    axes[-1].set_xlabel("t (s)")
    fig.suptitle("mavsitl: the paper's Fig. 10 (pelican, PD altitude and attitude control)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="fig10.png", metavar="PNG", help="output image (default fig10.png)")
    parser.add_argument(
        "--airframe", default="pelican", metavar="NAME|FILE", help="airframe (default pelican)"
    )
    parser.add_argument("--text", default=None, metavar="FILE", help="also write the metrics to FILE")


def main(args: argparse.Namespace) -> int:
    from mavsitl.cli import UserError, check_output_file, thrust_to_weight_problem
    from mavsitl.physics.airframe import load_airframe

    check_output_file(args.out, "--out")
    check_output_file(args.text, "--text")
    problem = thrust_to_weight_problem(load_airframe(args.airframe))
    if problem is not None:
        # The experiment starts in hover: an airframe that cannot hover has nothing to show.
        raise UserError(f"--airframe: {args.airframe}: {problem}")
    res = run_fig10(args.airframe)
    text = res.summary()
    print(text)
    if args.text:
        Path(args.text).write_text(text + "\n")
    try:
        write_png(res, args.out)
    except ModuleNotFoundError as exc:
        if exc.name != "matplotlib":
            raise
        print("mavsitl fig10: matplotlib is not installed (pip install 'mavsitl[plot]'); no PNG written")
        return 1
    print(f"wrote {args.out}")
    return 0 if math.isfinite(res.altitude_loss_m) else 1
