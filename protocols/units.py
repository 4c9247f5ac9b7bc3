"""Unit conversions between a pump's volume rate (uL/h, the wire's unit) and a drug rate (mg/s of
propofol, ug/s of remifentanil), through the syringe's concentration in ug/mL."""

from __future__ import annotations

import math
from typing import Final

from protocols.errors import ProtocolError

__all__ = [
    "UL_H_PER_ML_S",
    "UnitError",
    "mg_s_from_ul_h",
    "round_half_up",
    "ug_s_from_ul_h",
    "ul_h_from_mg_s",
    "ul_h_from_ug_s",
]

#: uL/h in 1 mL/s
UL_H_PER_ML_S: Final = 3_600_000


class UnitError(ProtocolError):
    """A rate or a concentration that has no volume rate (negative, not finite, zero)."""


#: how far from a half ``round_half_up`` skips the rounding to 9 decimals (which moves ``x`` by
#: at most 5e-10 and an ulp, so that it can only decide a value that close to a half)
_HALF_MARGIN: Final = 1e-6


def round_half_up(x: float) -> int:
    """Nearest integer, halves up; ``x`` is first rounded to 9 decimals so that a decimal half
    that binary floating point misses by an ulp (e.g. 2.675 * 100) still rounds up."""
    nearest = math.floor(x + 0.5)
    if _HALF_MARGIN < x + 0.5 - nearest < 1.0 - _HALF_MARGIN:
        return nearest  # not near a half: the rounding to 9 decimals changes nothing
    return math.floor(round(x, 9) + 0.5)


def ug_s_from_ul_h(rate_ul_h: float, concentration_ug_ml: float) -> float:
    """Drug rate in ug/s of a volume rate in uL/h: rate x concentration (exact, no rounding)."""
    return rate_ul_h * concentration_ug_ml / UL_H_PER_ML_S


def mg_s_from_ul_h(rate_ul_h: float, concentration_ug_ml: float) -> float:
    """Drug rate in mg/s of a volume rate in uL/h (exact, no rounding)."""
    return ug_s_from_ul_h(rate_ul_h, concentration_ug_ml) / 1000.0


def ul_h_from_ug_s(drug_rate_ug_s: float, concentration_ug_ml: float) -> int:
    """The PUMP_CMD rate in uL/h for a drug rate in ug/s.

    Rounded to the nearest 1 uL/h, halves up (the pump's resolution). Not clipped: the caller
    compares with the pump's ``max_rate_ul_h``.
    """
    if not (math.isfinite(drug_rate_ug_s) and drug_rate_ug_s >= 0.0):
        raise UnitError(f"drug_rate_ug_s: must be finite and >= 0 ug/s, got {drug_rate_ug_s!r}")
    if not (math.isfinite(concentration_ug_ml) and concentration_ug_ml > 0.0):
        raise UnitError(
            f"concentration_ug_ml: must be finite and > 0 ug/mL, got {concentration_ug_ml!r}"
        )
    return round_half_up(drug_rate_ug_s * UL_H_PER_ML_S / concentration_ug_ml)


def ul_h_from_mg_s(drug_rate_mg_s: float, concentration_ug_ml: float) -> int:
    """The PUMP_CMD rate in uL/h for a drug rate in mg/s (nearest 1 uL/h, halves up)."""
    if not (math.isfinite(drug_rate_mg_s) and drug_rate_mg_s >= 0.0):
        raise UnitError(f"drug_rate_mg_s: must be finite and >= 0 mg/s, got {drug_rate_mg_s!r}")
    return ul_h_from_ug_s(drug_rate_mg_s * 1000.0, concentration_ug_ml)
