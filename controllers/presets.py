"""The controller presets: where the reference study's code departs from its paper."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

__all__ = [
    "CONTROLLER_PRESETS",
    "CORRECTED_PRESET",
    "DEFAULT_CONTROLLER_PRESET",
    "LEGACY_PRESET",
    "ControllerPreset",
    "get_preset",
]


@dataclass(frozen=True)
class ControllerPreset:
    """The places where the reference study's code departs from its paper (the paper).

    Attributes
    ----------
    internal_coupling
        PK coupling of the EKF/NMPC internal model. Legacy: "legacy-transposed" (defect 4: the
        code built it from the 2023 simulator, k12 <-> k21 and k13 <-> k31 transposed);
        corrected: "exact".
    nmpc_first_update_step, mmpc_first_update_step
        First step k after whose optimisation the reference integrator updates y_ref. Legacy:
        the code's 90 (NMPC, 180 s) and 46 (MMPC, 92 s); corrected: the paper's "after 2
        minutes", k = 60 for both.
    mmpc_u_max
        Input bounds of the MMPC's NLP. Legacy: remifentanil 13.67 ug/s (the MMPC code);
        corrected: 16.67 ug/s, the pump limit the PID and the NMPC use.
    mmpc_initial_index
        The MMPC's model before its first switch. Legacy: the code's 13 (C50p 3.1154, C50r
        41.3719, gamma 1.43); corrected: the nominal model, 25.
    hysteresis
        The MMPC's switching threshold: "ramp" (the code's delta_k = min(k + 1, 30)) in both
        presets; "constant" is the paper's 30. Not a defect, so both presets keep the code's
        rule that the published results come from.
    """

    name: str
    internal_coupling: Literal["exact", "legacy-transposed"]
    nmpc_first_update_step: int
    mmpc_first_update_step: int
    mmpc_u_max: tuple[float, float]
    mmpc_initial_index: int
    hysteresis: Literal["ramp", "constant"] = "ramp"


LEGACY_PRESET = ControllerPreset(
    name="legacy",
    internal_coupling="legacy-transposed",
    nmpc_first_update_step=90,
    mmpc_first_update_step=46,
    mmpc_u_max=(6.67, 13.67),
    mmpc_initial_index=13,
)
CORRECTED_PRESET = ControllerPreset(
    name="corrected",
    internal_coupling="exact",
    nmpc_first_update_step=60,
    mmpc_first_update_step=60,
    mmpc_u_max=(6.67, 16.67),
    mmpc_initial_index=25,
)
CONTROLLER_PRESETS: dict[str, ControllerPreset] = {
    p.name: p for p in (CORRECTED_PRESET, LEGACY_PRESET)
}
DEFAULT_CONTROLLER_PRESET = CORRECTED_PRESET.name


def get_preset(preset: str | ControllerPreset) -> ControllerPreset:
    """A preset by name ("corrected", "legacy") or as given."""
    if isinstance(preset, ControllerPreset):
        return preset
    try:
        return CONTROLLER_PRESETS[preset]
    except KeyError:
        raise ValueError(
            f"preset: unknown {preset!r}, expected one of {sorted(CONTROLLER_PRESETS)}"
        ) from None
