"""ISA troposphere (ICAO Doc 7488, 0–11 km): static pressure and temperature from altitude, and back.

With a temperature offset ΔT (an "ISA+ΔT" day) the sea-level temperature is T0 + ΔT and the lapse
rate unchanged: ``T(h) = T0 + ΔT − L·h``, ``p(h) = p0·(1 − L·h/(T0 + ΔT))^(g0·M/(R·L))``. The altitude
is used as geopotential altitude (the difference to geometric altitude is 0.016 % at 1 km).
A pressure altimeter (:func:`pressure_altitude_m`) always assumes the standard day (ΔT = 0).
"""

from __future__ import annotations

from mavsitl.physics.airframe import G_M_S2 as G0_M_S2  # the ISA's g0 is standard gravity

P0_PA = 101325.0            # sea-level standard pressure
T0_K = 288.15               # sea-level standard temperature
LAPSE_K_M = 0.0065          # troposphere lapse rate
M_AIR_KG_MOL = 0.0289644    # molar mass of dry air
R_J_MOL_K = 8.3144598       # universal gas constant
EXPONENT = G0_M_S2 * M_AIR_KG_MOL / (R_J_MOL_K * LAPSE_K_M)  # ≈ 5.25588
TROPOPAUSE_M = 11000.0


def _check_alt(alt_m: float) -> None:
    if not (-1000.0 <= alt_m <= TROPOPAUSE_M):
        raise ValueError(f"altitude {alt_m} m is outside the ISA troposphere model [-1000, 11000] m")


def isa_temperature_K(alt_m: float, temperature_offset_K: float = 0.0) -> float:
    _check_alt(alt_m)
    return T0_K + temperature_offset_K - LAPSE_K_M * alt_m


def isa_pressure_Pa(alt_m: float, temperature_offset_K: float = 0.0) -> float:
    _check_alt(alt_m)
    return P0_PA * (1.0 - LAPSE_K_M * alt_m / (T0_K + temperature_offset_K)) ** EXPONENT


def pressure_altitude_m(pressure_Pa: float) -> float:
    """The standard-day altitude at which the ISA pressure equals ``pressure_Pa``."""
    if not pressure_Pa > 0:
        raise ValueError(f"pressure must be > 0 Pa, got {pressure_Pa}")
    return T0_K / LAPSE_K_M * (1.0 - (pressure_Pa / P0_PA) ** (1.0 / EXPONENT))
