"""The Earth's magnetic field from the World Magnetic Model (pygeomag; WMM2025 for 2025–2030).

The date is a fixed decimal year from the configuration (default :data:`DEFAULT_WMM_DECIMAL_YEAR`), not
the wall clock, so a seed reproduces a run on any day. pygeomag wants the altitude in km; the
WMM's altitude reference (ellipsoid or MSL) differs by the geoid undulation (~50 m), which changes the
field by < 1e-5 of its strength.
"""

from __future__ import annotations

import dataclasses

from pygeomag import GeoMag

DEFAULT_WMM_DECIMAL_YEAR = 2026.0
NT_PER_GAUSS = 1e5


@dataclasses.dataclass(frozen=True, slots=True)
class MagneticField:
    north_gauss: float
    east_gauss: float
    down_gauss: float
    declination_deg: float   # east of true north, positive east
    inclination_deg: float   # dip below horizontal, positive down
    strength_gauss: float

    @property
    def ned_gauss(self) -> tuple[float, float, float]:
        return (self.north_gauss, self.east_gauss, self.down_gauss)


class MagneticFieldModel:
    """WMM evaluation at a geodetic position for a fixed date."""

    def __init__(self, decimal_year: float = DEFAULT_WMM_DECIMAL_YEAR) -> None:
        # base_year picks the coefficient file whose 5-year span contains the date (pygeomag raises if none).
        self._model = GeoMag(base_year=decimal_year)
        self.decimal_year = float(decimal_year)
        start, end = self._model.life_span
        if not start <= self.decimal_year <= end:
            raise ValueError(f"WMM date {decimal_year} is outside the model's span {start}–{end}")

    @property
    def model_name(self) -> str:
        return self._model.model

    def field(self, lat_deg: float, lon_deg: float, alt_msl_m: float) -> MagneticField:
        r = self._model.calculate(glat=lat_deg, glon=lon_deg, alt=alt_msl_m * 1e-3, time=self.decimal_year)
        k = 1.0 / NT_PER_GAUSS
        return MagneticField(r.x * k, r.y * k, r.z * k, r.d, r.i, r.f * k)
