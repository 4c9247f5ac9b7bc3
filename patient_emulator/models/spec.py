"""The full description of one (virtual) patient: what population sampling produces and what
the patient model, the controllers' nominal models and the emulator are built from."""

from __future__ import annotations

import math
from dataclasses import dataclass

from patient_emulator.models.pd import NOMINAL_PD, BouillonParameters
from patient_emulator.models.pk import (
    DEFAULT_PROPOFOL_MODEL,
    DEFAULT_REMIFENTANIL_MODEL,
    Coupling,
    Covariates,
    Drug,
    PKParameters,
    Sex,
    get_model,
)

_PATIENT_FIELDS = ("age_yr", "height_cm", "weight_kg", "sex")
#: the embedded default patient (35 y, 170 cm, 70 kg, male)
DEFAULT_COVARIATES = Covariates(age_yr=35.0, height_cm=170.0, weight_kg=70.0, sex=Sex.MALE)


@dataclass(frozen=True)
class PatientSpec:
    """Covariates, the PK parameters of both drugs (already perturbed where sampled), the PD
    surface and the PK coupling convention ("exact", or the replication preset's
    "legacy-transposed")."""

    covariates: Covariates
    pk_propofol: PKParameters
    pk_remifentanil: PKParameters
    pd: BouillonParameters = NOMINAL_PD
    coupling: Coupling = "exact"
    propofol_model: str = DEFAULT_PROPOFOL_MODEL
    remifentanil_model: str = DEFAULT_REMIFENTANIL_MODEL


def nominal_spec(
    covariates: Covariates,
    propofol_model: str = DEFAULT_PROPOFOL_MODEL,
    remifentanil_model: str = DEFAULT_REMIFENTANIL_MODEL,
    pd: BouillonParameters = NOMINAL_PD,
    coupling: Coupling = "exact",
) -> PatientSpec:
    """The covariate model's patient without any random draw."""
    return PatientSpec(
        covariates=covariates,
        pk_propofol=get_model(Drug.PROPOFOL, propofol_model).parameters(covariates),
        pk_remifentanil=get_model(Drug.REMIFENTANIL, remifentanil_model).parameters(covariates),
        pd=pd,
        coupling=coupling,
        propofol_model=propofol_model,
        remifentanil_model=remifentanil_model,
    )


def parse_patient(text: str) -> Covariates:
    """``AGE,HEIGHT,WEIGHT,SEX`` (years, cm, kg, M or F) -> Covariates (ranges checked later,
    by the PK model, which knows its validity)."""
    parts = [p.strip() for p in text.split(",")]
    if len(parts) != len(_PATIENT_FIELDS):
        raise ValueError(
            f"expected AGE,HEIGHT,WEIGHT,SEX ({len(_PATIENT_FIELDS)} fields), "
            f"got {len(parts)} in {text!r}"
        )
    numbers: list[float] = []
    for field, part in zip(_PATIENT_FIELDS[:3], parts[:3], strict=True):
        try:
            value = float(part)
        except ValueError:
            raise ValueError(f"{field}: {part!r} is not a number") from None
        if not math.isfinite(value):
            raise ValueError(f"{field}: {part!r} is not finite")
        numbers.append(value)
    age_yr, height_cm, weight_kg = numbers
    return Covariates(age_yr, height_cm, weight_kg, Sex.parse(parts[3]))
