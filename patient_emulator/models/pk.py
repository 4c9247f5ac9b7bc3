"""Pharmacokinetic covariate models and their state-space form.

Each model is a table of covariate formulas with its citation (:class:`PKModel`). The formulas
are the published ones as the reference simulator (PAS 1.0.0) computes them
(the reference simulator, PAS); where PAS departs from the publication we follow the
publication and say so in the model's ``note``.

States are concentrations: ``[C1 plasma, C2, C3, Ce]`` in ug/mL (= mg/L) for propofol and
ng/mL (= ug/L) for remifentanil; the input is mg/s (propofol) or ug/s (remifentanil), so
``B = [1/V1, 0, 0, 0]`` in 1/L and the rate constants are in 1/s.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, fields, replace
from types import MappingProxyType
from typing import Literal

import numpy as np
import numpy.typing as npt
import scipy.linalg

from protocols.errors import TivaHilError

FloatArray = npt.NDArray[np.float64]

N_PK_STATES = 4  # C1, C2, C3, Ce


class Sex(enum.Enum):
    MALE = "M"
    FEMALE = "F"

    @classmethod
    def parse(cls, text: str) -> Sex:
        try:
            return cls(text.strip().upper())
        except ValueError:
            raise ValueError(f"sex: expected 'M' or 'F', got {text!r}") from None


class Drug(enum.Enum):
    PROPOFOL = "propofol"
    REMIFENTANIL = "remifentanil"


class CovariateError(TivaHilError, ValueError):
    """A covariate is outside the validity range of a model (names the field, range, value)."""


@dataclass(frozen=True)
class Covariates:
    """Patient covariates: age in years, height in cm, weight in kg, sex."""

    age_yr: float
    height_cm: float
    weight_kg: float
    sex: Sex

    @property
    def is_male(self) -> bool:
        return self.sex is Sex.MALE

    @property
    def bmi_kg_m2(self) -> float:
        return self.weight_kg / (self.height_cm / 100.0) ** 2

    @property
    def lbm_james_kg(self) -> float:
        """Lean body mass, James (1976): 1.1 W - 128 (W/H)^2 (male), 1.07 W - 148 (W/H)^2."""
        w, h = self.weight_kg, self.height_cm
        if self.is_male:
            return 1.1 * w - 128.0 * (w / h) ** 2
        return 1.07 * w - 148.0 * (w / h) ** 2

    @property
    def ffm_al_sallami_kg(self) -> float:
        """Fat-free mass, Al-Sallami (2015), as used by the Eleveld models."""
        w, age, bmi = self.weight_kg, self.age_yr, self.bmi_kg_m2
        if self.is_male:
            return (0.88 + 0.12 / (1.0 + (age / 13.4) ** -12.7)) * (
                9270.0 * w / (6680.0 + 216.0 * bmi)
            )
        return (1.11 - 0.11 / (1.0 + (age / 7.1) ** -1.1)) * (9270.0 * w / (8780.0 + 244.0 * bmi))


#: The reference patient of the Eleveld models (and the "nominal man" of the paper's Table I).
REFERENCE_MAN = Covariates(age_yr=35.0, height_cm=170.0, weight_kg=70.0, sex=Sex.MALE)


@dataclass(frozen=True)
class PKParameters:
    """Three-compartment PK parameters plus the effect-site rate constant."""

    v1_l: float
    v2_l: float
    v3_l: float
    cl1_l_min: float
    cl2_l_min: float
    cl3_l_min: float
    ke0_per_min: float

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{f.name}: must be finite and > 0, got {value!r}")

    @property
    def k10_per_min(self) -> float:
        return self.cl1_l_min / self.v1_l

    @property
    def k12_per_min(self) -> float:
        return self.cl2_l_min / self.v1_l

    @property
    def k13_per_min(self) -> float:
        return self.cl3_l_min / self.v1_l

    @property
    def k21_per_min(self) -> float:
        return self.cl2_l_min / self.v2_l

    @property
    def k31_per_min(self) -> float:
        return self.cl3_l_min / self.v3_l

    def as_array(self) -> FloatArray:
        return np.array([getattr(self, f.name) for f in fields(self)], dtype=float)

    @classmethod
    def from_array(cls, values: npt.ArrayLike) -> PKParameters:
        arr = np.asarray(values, dtype=float)
        names = [f.name for f in fields(cls)]
        if arr.shape != (len(names),):
            raise ValueError(f"PK parameter array: expected shape ({len(names)},), got {arr.shape}")
        return cls(**{n: float(v) for n, v in zip(names, arr, strict=True)})

    def scaled(self, **factors: float) -> PKParameters:
        """Return a copy with the named parameters multiplied by the given factors."""
        return replace(self, **{k: getattr(self, k) * v for k, v in factors.items()})


PK_PARAMETER_NAMES: tuple[str, ...] = tuple(f.name for f in fields(PKParameters))

Formula = Callable[[Covariates], float]


@dataclass(frozen=True)
class Validity:
    field: str
    low: float
    high: float
    unit: str


# The envelope in which the adult covariate models are used here: it holds the study's population
# (18..69 y, 150..189 cm, 50..99 kg) and the reference vectors' patients (up to 70 y, 190 cm,
# 100 kg). Outside it, extrapolation is refused.
ADULT_ENVELOPE: tuple[Validity, ...] = (
    Validity("age_yr", 18.0, 90.0, "yr"),
    Validity("height_cm", 140.0, 210.0, "cm"),
    Validity("weight_kg", 40.0, 160.0, "kg"),
)


@dataclass(frozen=True)
class PKModel:
    """A PK covariate model: one formula per parameter, with its citation."""

    name: str
    drug: Drug
    citation: str
    formulas: Mapping[str, Formula]
    validity: tuple[Validity, ...] = ADULT_ENVELOPE
    uses_james_lbm: bool = False
    note: str = ""

    def __post_init__(self) -> None:
        missing = set(PK_PARAMETER_NAMES) - set(self.formulas)
        if missing:
            raise ValueError(f"PK model {self.name}: missing formulas for {sorted(missing)}")
        object.__setattr__(self, "formulas", MappingProxyType(dict(self.formulas)))

    def check(self, cov: Covariates) -> None:
        """Refuse covariates outside this model's validity (names the field, range and value)."""
        for v in self.validity:
            value = getattr(cov, v.field)
            if not (v.low <= value <= v.high):
                raise CovariateError(
                    f"{v.field}: {value!r} {v.unit} is outside the validity range "
                    f"[{v.low:g}, {v.high:g}] {v.unit} of the {self.name} model"
                )
        if self.uses_james_lbm:
            # The James formula peaks at W = a H^2 / (2 b) and falls beyond: LBM is meaningless.
            a, b = (1.1, 128.0) if cov.is_male else (1.07, 148.0)
            w_max = a * cov.height_cm**2 / (2.0 * b)
            if cov.weight_kg > w_max:
                raise CovariateError(
                    f"weight_kg: {cov.weight_kg!r} kg exceeds {w_max:.1f} kg, the limit of the "
                    f"James lean-body-mass formula at height_cm={cov.height_cm:g} "
                    f"(sex {cov.sex.value}), used by the {self.name} model"
                )

    def parameters(self, cov: Covariates) -> PKParameters:
        self.check(cov)
        return PKParameters(
            **{name: float(self.formulas[name](cov)) for name in PK_PARAMETER_NAMES}
        )


# --------------------------------------------------------------------------------------------
# Propofol
# --------------------------------------------------------------------------------------------

SCHNIDER = PKModel(
    name="schnider",
    drug=Drug.PROPOFOL,
    citation=(
        "Schnider TW, Minto CF, et al. The influence of method of administration and covariates "
        "on the pharmacokinetics of propofol in adult volunteers. Anesthesiology 1998;88:1170-82; "
        "and the influence of age on propofol pharmacodynamics. Anesthesiology 1999;90:1502-16."
    ),
    formulas={
        "v1_l": lambda c: 4.27,
        "v2_l": lambda c: 18.9 - 0.391 * (c.age_yr - 53.0),
        "v3_l": lambda c: 238.0,
        "cl1_l_min": lambda c: (
            1.89
            + 0.0456 * (c.weight_kg - 77.0)
            - 0.0681 * (c.lbm_james_kg - 59.0)
            + 0.0264 * (c.height_cm - 177.0)
        ),
        "cl2_l_min": lambda c: 1.29 - 0.024 * (c.age_yr - 53.0),
        "cl3_l_min": lambda c: 0.836,
        "ke0_per_min": lambda c: 0.456,
    },
    uses_james_lbm=True,
)


def _marsh(ke0_per_min: float, name: str, citation: str) -> PKModel:
    return PKModel(
        name=name,
        drug=Drug.PROPOFOL,
        citation=citation,
        formulas={
            "v1_l": lambda c: 0.228 * c.weight_kg,
            "v2_l": lambda c: 0.463 * c.weight_kg,
            "v3_l": lambda c: 2.893 * c.weight_kg,
            "cl1_l_min": lambda c: 0.119 * 0.228 * c.weight_kg,
            "cl2_l_min": lambda c: 0.112 * 0.228 * c.weight_kg,
            "cl3_l_min": lambda c: 0.042 * 0.228 * c.weight_kg,
            "ke0_per_min": lambda c: ke0_per_min,
        },
    )


_MARSH_CITATION = (
    "Marsh B, White M, Morton N, Kenny GN. Pharmacokinetic model driven infusion of propofol in "
    "children. Br J Anaesth 1991;67:41-8."
)
MARSH_INITIAL = _marsh(0.26, "marsh-initial", _MARSH_CITATION + " ke0 0.26 /min.")
MARSH_MODIFIED = _marsh(
    1.2,
    "marsh-modified",
    _MARSH_CITATION + " Modified ke0 1.2 /min: Struys MM et al. Anesthesiology 2000;92:399-406.",
)


def _schuttler_cl1(c: Covariates) -> float:
    cl1 = 1.44 * (c.weight_kg / 70.0) ** 0.75
    if c.age_yr > 60.0:
        cl1 -= 0.045 * (c.age_yr - 60.0)
    return cl1


SCHUTTLER = PKModel(
    name="schuttler",
    drug=Drug.PROPOFOL,
    citation=(
        "Schuttler J, Ihmsen H. Population pharmacokinetics of propofol: a multicenter study. "
        "Anesthesiology 2000;92:727-38."
    ),
    formulas={
        "v1_l": lambda c: 9.3 * (c.weight_kg / 70.0) ** 0.71 * (c.age_yr / 30.0) ** -0.39,
        "v2_l": lambda c: 44.2 * (c.weight_kg / 70.0) ** 0.61,
        "v3_l": lambda c: 266.0,
        "cl1_l_min": _schuttler_cl1,
        "cl2_l_min": lambda c: 2.25 * (c.weight_kg / 70.0) ** 0.62,
        "cl3_l_min": lambda c: 0.92 * (c.weight_kg / 70.0) ** 0.55,
        "ke0_per_min": lambda c: 1.2,
    },
    note="ke0 1.2 /min borrowed from Marsh modified (the paper has no PD model), as PAS does.",
)


def _f_sig(x: float, c50: float, gamma: float) -> float:
    return x**gamma / (c50**gamma + x**gamma)


def _pma_weeks(c: Covariates) -> float:
    return 52.0 * (c.age_yr + 40.0 / 52.0)


# Eleveld 2018 thetas at the full precision of the publication's supplement.
_ELEVELD_P_V2_REF_L = 25.5013145036879
_ELEVELD_P_V3_REF_L = 272.8166615043603


def _eleveld_p_cl1(c: Covariates) -> float:
    f_clmat = _f_sig(_pma_weeks(c), 42.2760190602615, 9.0548452392807)
    f_clmat_ref = _f_sig(_pma_weeks(REFERENCE_MAN), 42.2760190602615, 9.0548452392807)
    theta = 1.7895836588902 if c.is_male else 2.1002218877899
    return (
        theta
        * (c.weight_kg / 70.0) ** 0.75
        * (f_clmat / f_clmat_ref)
        * math.exp(-0.00285709 * c.age_yr)
    )


def _eleveld_p_v2(c: Covariates) -> float:
    return _ELEVELD_P_V2_REF_L * (c.weight_kg / 70.0) * math.exp(-0.015633 * (c.age_yr - 35.0))


def _eleveld_p_v3(c: Covariates) -> float:
    return (
        _ELEVELD_P_V3_REF_L
        * (c.ffm_al_sallami_kg / REFERENCE_MAN.ffm_al_sallami_kg)
        * math.exp(-0.0138166 * c.age_yr)
    )


def _eleveld_p_q2(c: Covariates) -> float:
    f_q3mat = _f_sig(_pma_weeks(c), 68.2767978846832, 1.0)
    return (
        1.7500983738779
        * (_eleveld_p_v2(c) / _ELEVELD_P_V2_REF_L) ** 0.75
        * (1.0 + 1.3042680471360 * (1.0 - f_q3mat))
    )


def _eleveld_p_q3(c: Covariates) -> float:
    f_q3mat = _f_sig(_pma_weeks(c), 68.2767978846832, 1.0)
    f_q3mat_ref = _f_sig(_pma_weeks(REFERENCE_MAN), 68.2767978846832, 1.0)
    return (
        1.1085424008536 * (_eleveld_p_v3(c) / _ELEVELD_P_V3_REF_L) ** 0.75 * (f_q3mat / f_q3mat_ref)
    )


ELEVELD_PROPOFOL = PKModel(
    name="eleveld",
    drug=Drug.PROPOFOL,
    citation=(
        "Eleveld DJ, Colin P, Absalom AR, Struys MMRF. Pharmacokinetic-pharmacodynamic model for "
        "propofol for broad application in anaesthesia and sedation. Br J Anaesth "
        "2018;120:942-59. Arterial sampling, with concomitant opiates."
    ),
    formulas={
        "v1_l": lambda c: (
            6.2830780766822
            * _f_sig(c.weight_kg, 33.5531248778544, 1.0)
            / _f_sig(70.0, 33.5531248778544, 1.0)
        ),
        "v2_l": _eleveld_p_v2,
        "v3_l": _eleveld_p_v3,
        "cl1_l_min": _eleveld_p_cl1,
        "cl2_l_min": _eleveld_p_q2,
        "cl3_l_min": _eleveld_p_q3,
        "ke0_per_min": lambda c: 0.146 * (c.weight_kg / 70.0) ** -0.25,
    },
    note="Opiates on (V3, CL1 age terms), arterial: the nominal 35-yr male has V3 = 168.2 L.",
)

# --------------------------------------------------------------------------------------------
# Remifentanil
# --------------------------------------------------------------------------------------------

MINTO = PKModel(
    name="minto",
    drug=Drug.REMIFENTANIL,
    citation=(
        "Minto CF, Schnider TW, Egan TD, et al. Influence of age and gender on the "
        "pharmacokinetics and pharmacodynamics of remifentanil. Anesthesiology 1997;86:10-23."
    ),
    formulas={
        "v1_l": lambda c: 5.1 - 0.0201 * (c.age_yr - 40.0) + 0.072 * (c.lbm_james_kg - 55.0),
        "v2_l": lambda c: 9.82 - 0.0811 * (c.age_yr - 40.0) + 0.108 * (c.lbm_james_kg - 55.0),
        "v3_l": lambda c: 5.42,
        "cl1_l_min": lambda c: 2.6 - 0.0162 * (c.age_yr - 40.0) + 0.0191 * (c.lbm_james_kg - 55.0),
        "cl2_l_min": lambda c: 2.05 - 0.0301 * (c.age_yr - 40.0),
        "cl3_l_min": lambda c: 0.076 - 0.00113 * (c.age_yr - 40.0),
        "ke0_per_min": lambda c: 0.595 - 0.007 * (c.age_yr - 40.0),
    },
    uses_james_lbm=True,
)

#: V2 of the Eleveld 2017 remifentanil model, as published (Table 2 of the paper).
ELEVELD_REMI_V2_REF_L = 8.82
#: The value PAS 1.0.0 uses instead (a typo; it changes V2 and k21 only, Q2 is unaffected).
PAS_ELEVELD_REMI_V2_REF_L = 8.882


def _eleveld_r_size(c: Covariates) -> float:
    return c.ffm_al_sallami_kg / REFERENCE_MAN.ffm_al_sallami_kg


def _eleveld_r_ksex(c: Covariates) -> float:
    if c.is_male:
        return 1.0
    return 1.0 + 0.470 * _f_sig(c.age_yr, 12.0, 6.0) * (1.0 - _f_sig(c.age_yr, 45.0, 6.0))


def _eleveld_r_v2(c: Covariates) -> float:
    return ELEVELD_REMI_V2_REF_L * _eleveld_r_size(c) * math.exp(-0.00327 * (c.age_yr - 35.0))


def _eleveld_r_v3(c: Covariates) -> float:
    return (
        5.03
        * _eleveld_r_size(c)
        * math.exp(-0.0315 * (c.age_yr - 35.0))
        * math.exp(-0.0260 * (c.weight_kg - 70.0))
    )


ELEVELD_REMIFENTANIL = PKModel(
    name="eleveld",
    drug=Drug.REMIFENTANIL,
    citation=(
        "Eleveld DJ, Proost JH, Vereecke H, et al. An allometric model of remifentanil "
        "pharmacokinetics and pharmacodynamics. Anesthesiology 2017;126:1005-18."
    ),
    formulas={
        "v1_l": lambda c: 5.81 * _eleveld_r_size(c) * math.exp(-0.00554 * (c.age_yr - 35.0)),
        "v2_l": _eleveld_r_v2,
        "v3_l": _eleveld_r_v3,
        "cl1_l_min": lambda c: (
            2.58
            * _eleveld_r_size(c) ** 0.75
            * (_f_sig(c.weight_kg, 2.88, 2.0) / _f_sig(70.0, 2.88, 2.0))
            * _eleveld_r_ksex(c)
            * math.exp(-0.00327 * (c.age_yr - 35.0))
        ),
        "cl2_l_min": lambda c: (
            1.72
            * (_eleveld_r_v2(c) / ELEVELD_REMI_V2_REF_L) ** 0.75
            * math.exp(-0.00554 * (c.age_yr - 35.0))
            * _eleveld_r_ksex(c)
        ),
        "cl3_l_min": lambda c: (
            0.124 * (_eleveld_r_v3(c) / 5.03) ** 0.75 * math.exp(-0.00554 * (c.age_yr - 35.0))
        ),
        "ke0_per_min": lambda c: 1.09 * math.exp(-0.0289 * (c.age_yr - 35.0)),
    },
    note=(
        "V2 = 8.82 L as published; PAS 1.0.0 uses 8.882 L (V2 and k21 differ by that ratio, "
        "Q2 does not, since it scales with V2/V2ref)."
    ),
)

PROPOFOL_MODELS: Mapping[str, PKModel] = MappingProxyType(
    {m.name: m for m in (SCHNIDER, MARSH_INITIAL, MARSH_MODIFIED, SCHUTTLER, ELEVELD_PROPOFOL)}
)
REMIFENTANIL_MODELS: Mapping[str, PKModel] = MappingProxyType(
    {m.name: m for m in (MINTO, ELEVELD_REMIFENTANIL)}
)
DEFAULT_PROPOFOL_MODEL = "schnider"
DEFAULT_REMIFENTANIL_MODEL = "minto"


def get_model(drug: Drug, name: str) -> PKModel:
    table = PROPOFOL_MODELS if drug is Drug.PROPOFOL else REMIFENTANIL_MODELS
    try:
        return table[name]
    except KeyError:
        raise ValueError(
            f"pk model for {drug.value}: unknown {name!r}, expected one of {sorted(table)}"
        ) from None


# --------------------------------------------------------------------------------------------
# State space and exact zero-order-hold discretisation
# --------------------------------------------------------------------------------------------

Coupling = Literal["exact", "legacy-transposed"]


def continuous_matrices(
    params: PKParameters, coupling: Coupling = "exact"
) -> tuple[FloatArray, FloatArray]:
    """Continuous (A in 1/s, B in 1/L) for states [C1, C2, C3, Ce].

    ``coupling="legacy-transposed"`` reproduces defect 1 of the 2023 reference simulator: the
    off-diagonal coupling terms are transposed (k21, k31 in row 0; k12, k13 in column 0: the
    amount-form coupling in the concentration-form matrix), the diagonal is not. It is the
    similarity transform diag(1, V2/V1, V3/V1, 1) of the exact matrix, so C1 and Ce (hence BIS)
    are unchanged while the peripheral states read amount / V1; it matters to a state estimator.
    Swapping the rate constants on the diagonal too would change the plasma dynamics, and would
    not reproduce the paper's PID row (checked by tests/unit/test_population.py). It exists
    only for the replication presets.
    """
    if coupling not in ("exact", "legacy-transposed"):
        raise ValueError(f"coupling: expected 'exact' or 'legacy-transposed', got {coupling!r}")
    k10 = params.k10_per_min / 60.0
    k12 = params.k12_per_min / 60.0
    k13 = params.k13_per_min / 60.0
    k21 = params.k21_per_min / 60.0
    k31 = params.k31_per_min / 60.0
    ke0 = params.ke0_per_min / 60.0
    A = np.array(
        [
            [-(k10 + k12 + k13), k12, k13, 0.0],
            [k21, -k21, 0.0, 0.0],
            [k31, 0.0, -k31, 0.0],
            [ke0, 0.0, 0.0, -ke0],
        ]
    )
    if coupling == "legacy-transposed":
        A[[0, 1], [1, 0]] = A[[1, 0], [0, 1]]
        A[[0, 2], [2, 0]] = A[[2, 0], [0, 2]]
    B = np.array([1.0 / params.v1_l, 0.0, 0.0, 0.0])
    return A, B


def zoh(A: npt.ArrayLike, B: npt.ArrayLike, ts_s: float) -> tuple[FloatArray, FloatArray]:
    """Exact zero-order-hold discretisation: expm([[A, B], [0, 0]] ts).

    Accepts a single system (A: (n, n), B: (n,)) or a batch (A: (m, n, n), B: (m, n)).
    """
    if not (math.isfinite(ts_s) and ts_s > 0.0):
        raise ValueError(f"ts_s: sampling time must be finite and > 0 s, got {ts_s!r}")
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    n = A.shape[-1]
    M = np.zeros((*A.shape[:-2], n + 1, n + 1))
    M[..., :n, :n] = A * ts_s
    M[..., :n, n] = B * ts_s
    E = scipy.linalg.expm(M)
    return E[..., :n, :n], E[..., :n, n]


def discrete_matrices(
    params: PKParameters, ts_s: float, coupling: Coupling = "exact"
) -> tuple[FloatArray, FloatArray]:
    """(Ad, Bd) of one drug's 4-state PK at sampling time ``ts_s`` (exact zero-order hold).

    ``x[k+1] = Ad x[k] + Bd u[k]`` with x in ug/mL (propofol) or ng/mL (remifentanil) and u in
    mg/s or ug/s held constant over the step.
    """
    A, B = continuous_matrices(params, coupling)
    return zoh(A, B, ts_s)
