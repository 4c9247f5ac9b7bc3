"""PK/PD conformance with the reference simulator PAS 1.0.0 (../shared/reference/pas/).

PAS models 6 (propofol) and 5 (remifentanil) states: ours plus hemodynamic effect sites driven by
C1 that feed nothing back, so our 4 states must equal PAS's first 4 exactly in law; tolerance is
1e-9 relative or 1e-12 absolute (float64 rounding of different operation orders).
"""

from __future__ import annotations

import csv
import re
from pathlib import Path

import numpy as np
import pytest

from patient_emulator.models.pk import (
    ELEVELD_REMI_V2_REF_L,
    PAS_ELEVELD_REMI_V2_REF_L,
    REFERENCE_MAN,
    Covariates,
    Drug,
    Sex,
    continuous_matrices,
    discrete_matrices,
    get_model,
)
from patient_emulator.models.spec import nominal_spec
from patient_emulator.patient import Patient, PatientBatch

RTOL = 1e-9
ATOL = 1e-12

PAS_MODEL_NAMES = {
    "Schnider": "schnider",
    "Marsh_initial": "marsh-initial",
    "Marsh_modified": "marsh-modified",
    "Schuttler": "schuttler",
    "Eleveld": "eleveld",
    "Minto": "minto",
}
TRAJ_FILES = (
    "traj_p1_35y_170cm_70kg_M.csv",
    "traj_p2_70y_160cm_55kg_F.csv",
    "traj_p3_20y_190cm_100kg_M.csv",
)


def covariates_of(pas_patient: str) -> Covariates:
    """'p2_70y_160cm_55kg_F' -> Covariates(70, 160, 55, F)."""
    m = re.fullmatch(r"p\d+_(\d+)y_(\d+)cm_(\d+)kg_([MF])(?:\.csv)?", pas_patient)
    assert m, pas_patient
    return Covariates(float(m[1]), float(m[2]), float(m[3]), Sex(m[4]))


def test_covariate_parser_reads_the_file_names() -> None:
    assert covariates_of("traj_p1_35y_170cm_70kg_M.csv"[5:]) == REFERENCE_MAN
    assert covariates_of("p2_70y_160cm_55kg_F") == Covariates(70.0, 160.0, 55.0, Sex.FEMALE)


# --------------------------------------------------------------------------------------------
# pk_params_all_models.csv
# --------------------------------------------------------------------------------------------


def _pk_rows(pas_dir: Path) -> list[dict[str, str]]:
    with (pas_dir / "pk_params_all_models.csv").open(newline="") as f:
        return list(csv.DictReader(f))


def _ours(row: dict[str, str]) -> dict[str, float]:
    cov = covariates_of(row["patient"])
    drug = Drug(row["drug"].lower())
    p = get_model(drug, PAS_MODEL_NAMES[row["model"]]).parameters(cov)
    return {
        "lbm_kg": cov.lbm_james_kg,
        "V1_L": p.v1_l,
        "V2_L": p.v2_l,
        "V3_L": p.v3_l,
        "CL1_L_min": p.cl1_l_min,
        "CL2_L_min": p.cl2_l_min,
        "CL3_L_min": p.cl3_l_min,
        "k10_min": p.k10_per_min,
        "k12_min": p.k12_per_min,
        "k13_min": p.k13_per_min,
        "k21_min": p.k21_per_min,
        "k31_min": p.k31_per_min,
        "ke0_min": p.ke0_per_min,
    }


def test_pk_table_covers_every_model_and_patient(pas_dir: Path) -> None:
    rows = _pk_rows(pas_dir)
    assert len(rows) == 4 * 7
    assert {r["model"] for r in rows} == set(PAS_MODEL_NAMES)
    # the hemodynamic ke columns are PAS's MAP effect sites, which we do not model
    assert set(rows[0]) - set(_ours(rows[0])) == {
        "patient",
        "drug",
        "model",
        "ke_map1_min",
        "ke_map2_min",
    }


@pytest.mark.parametrize("index", range(28))
def test_pk_parameters_match_pas(pas_dir: Path, index: int) -> None:
    row = _pk_rows(pas_dir)[index]
    ours = _ours(row)
    eleveld_remi = row["drug"] == "Remifentanil" and row["model"] == "Eleveld"
    for column, value in ours.items():
        expected = float(row[column])
        if eleveld_remi and column in ("V2_L", "k21_min"):
            continue  # the documented deviation, asserted below
        assert value == pytest.approx(expected, rel=RTOL, abs=ATOL), (row["patient"], column)


@pytest.mark.parametrize("patient", ["p1_35y_170cm_70kg_M", "p2_70y_160cm_55kg_F",
                                     "p3_20y_190cm_100kg_M", "p4_55y_175cm_80kg_F"])  # fmt: skip
def test_eleveld_remifentanil_deviation_is_exactly_the_v2_typo(pas_dir: Path, patient: str) -> None:
    """PAS uses V2ref = 8.882 L where Eleveld 2017 publishes 8.82 L: V2 and k21 (= Q2/V2)
    scale by 8.82/8.882, Q2 (which scales with V2/V2ref) and everything else are equal."""
    (row,) = [
        r
        for r in _pk_rows(pas_dir)
        if r["patient"] == patient and r["drug"] == "Remifentanil" and r["model"] == "Eleveld"
    ]
    ours = _ours(row)
    ratio = ELEVELD_REMI_V2_REF_L / PAS_ELEVELD_REMI_V2_REF_L
    assert ratio == pytest.approx(8.82 / 8.882, rel=1e-15)
    assert ours["V2_L"] == pytest.approx(float(row["V2_L"]) * ratio, rel=RTOL)
    assert ours["k21_min"] == pytest.approx(float(row["k21_min"]) / ratio, rel=RTOL)
    # and the deviation is real (not within tolerance)
    assert abs(ours["V2_L"] / float(row["V2_L"]) - 1.0) > 1e-3
    for column in ("CL2_L_min", "V1_L", "V3_L", "CL1_L_min", "CL3_L_min", "ke0_min"):
        assert ours[column] == pytest.approx(float(row[column]), rel=RTOL, abs=ATOL), column


# --------------------------------------------------------------------------------------------
# mat_*.csv (nominal p1)
# --------------------------------------------------------------------------------------------

MODEL_OF = {Drug.PROPOFOL: "schnider", Drug.REMIFENTANIL: "minto"}


def _mat(pas_dir: Path, drug: Drug, name: str) -> np.ndarray:
    return np.loadtxt(pas_dir / f"mat_{drug.value}_{name}.csv", delimiter=",", ndmin=1)


@pytest.mark.parametrize("drug", list(Drug))
def test_continuous_matrices_are_pas_first_four_states(pas_dir: Path, drug: Drug) -> None:
    params = get_model(drug, MODEL_OF[drug]).parameters(REFERENCE_MAN)
    A, B = continuous_matrices(params)
    A_pas = _mat(pas_dir, drug, "A_cont_per_s")
    B_pas = _mat(pas_dir, drug, "B_cont_per_L")
    assert A_pas.shape == ({Drug.PROPOFOL: 6, Drug.REMIFENTANIL: 5}[drug],) * 2
    # PAS's extra states do not feed back into ours: the truncation is exact
    assert np.all(A_pas[:4, 4:] == 0.0)
    assert np.all(B_pas[4:] == 0.0)
    np.testing.assert_allclose(A, A_pas[:4, :4], rtol=RTOL, atol=ATOL)
    np.testing.assert_allclose(B, B_pas[:4], rtol=RTOL, atol=ATOL)
    C_pas = _mat(pas_dir, drug, "C")
    ce_only = np.zeros(len(C_pas))
    ce_only[3] = 1.0
    np.testing.assert_array_equal(C_pas, ce_only)  # C selects Ce, our state index 3


@pytest.mark.parametrize("drug", list(Drug))
@pytest.mark.parametrize("ts_s", [1, 2])
def test_discrete_matrices_are_pas_first_four_states(pas_dir: Path, drug: Drug, ts_s: int) -> None:
    Ad_pas = _mat(pas_dir, drug, f"Ad_ts{ts_s}")
    Bd_pas = _mat(pas_dir, drug, f"Bd_ts{ts_s}")
    assert np.all(Ad_pas[:4, 4:] == 0.0)
    params = get_model(drug, MODEL_OF[drug]).parameters(REFERENCE_MAN)
    Ad, Bd = discrete_matrices(params, float(ts_s))
    np.testing.assert_allclose(Ad, Ad_pas[:4, :4], rtol=RTOL, atol=ATOL)
    np.testing.assert_allclose(Bd, Bd_pas[:4], rtol=RTOL, atol=ATOL)
    # the patient objects carry the same matrices
    spec = nominal_spec(REFERENCE_MAN)
    patient = Patient(spec, ts_s=float(ts_s))
    batch = PatientBatch([spec, spec], ts_s=float(ts_s))
    if drug is Drug.PROPOFOL:
        mats = [(patient.ad_propofol, patient.bd_propofol)]
        mats += [(batch.ad_propofol[i], batch.bd_propofol[i]) for i in range(2)]
    else:
        mats = [(patient.ad_remifentanil, patient.bd_remifentanil)]
        mats += [(batch.ad_remifentanil[i], batch.bd_remifentanil[i]) for i in range(2)]
    for ad, bd in mats:
        np.testing.assert_allclose(ad, Ad_pas[:4, :4], rtol=RTOL, atol=ATOL)
        np.testing.assert_allclose(bd, Bd_pas[:4], rtol=RTOL, atol=ATOL)


# --------------------------------------------------------------------------------------------
# traj_*.csv: 1201 rows, Patient and PatientBatch
# --------------------------------------------------------------------------------------------

#: PAS column -> (drug, state index); BIS separately
STATE_COLUMNS = {
    "Cp_propo_ug_ml": ("p", 0),
    "xp2": ("p", 1),
    "xp3": ("p", 2),
    "Ce_propo_ug_ml": ("p", 3),
    "Cp_remi_ng_ml": ("r", 0),
    "xr2": ("r", 1),
    "xr3": ("r", 2),
    "Ce_remi_ng_ml": ("r", 3),
}


def _traj(pas_dir: Path, name: str) -> dict[str, np.ndarray]:
    data = np.genfromtxt(pas_dir / name, delimiter=",", names=True)
    return {c: np.asarray(data[c], dtype=float) for c in data.dtype.names}


def _pas_state_rows(ref: dict[str, np.ndarray], column: str) -> np.ndarray:
    # PAS leaves the peripheral-state columns empty on row 0 (the zero initial state)
    values = ref[column].copy()
    assert np.isnan(values[0]) or values[0] == 0.0
    values[0] = 0.0
    return values


def _run_single(spec, u_p: np.ndarray, u_r: np.ndarray):
    patient = Patient(spec)
    xp = [patient.x_propofol_ug_ml.copy()]
    xr = [patient.x_remifentanil_ng_ml.copy()]
    bis = [patient.bis]
    for k in range(len(u_p)):
        returned = patient.step(u_p[k], u_r[k])
        assert returned == patient.bis
        xp.append(patient.x_propofol_ug_ml.copy())
        xr.append(patient.x_remifentanil_ng_ml.copy())
        bis.append(returned)
    assert patient.t_s == float(len(u_p))
    return np.array(xp), np.array(xr), np.array(bis)


def _check(ref: dict[str, np.ndarray], xp: np.ndarray, xr: np.ndarray, bis: np.ndarray) -> None:
    assert len(bis) == len(ref["t_s"]) == 1201
    states = {"p": xp, "r": xr}
    for column, (drug, i) in STATE_COLUMNS.items():
        np.testing.assert_allclose(
            states[drug][:, i], _pas_state_rows(ref, column), rtol=RTOL, atol=ATOL, err_msg=column
        )
    np.testing.assert_allclose(bis, ref["BIS"], rtol=RTOL, atol=ATOL, err_msg="BIS")
    assert bis[0] == 97.4  # row 0 is the zero state: BIS = E0


def _inputs(ref: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    u_p, u_r = ref["u_propo_mg_s"][:-1], ref["u_remi_ug_s"][:-1]
    assert np.isnan(ref["u_propo_mg_s"][-1])
    assert np.all(u_p[:60] == 2.0) and np.all(u_p[60:] == 0.1)
    return u_p, u_r


@pytest.mark.parametrize("name", TRAJ_FILES)
def test_patient_reproduces_pas_trajectory(pas_dir: Path, name: str) -> None:
    ref = _traj(pas_dir, name)
    u_p, u_r = _inputs(ref)
    spec = nominal_spec(covariates_of(name[5:]))
    _check(ref, *_run_single(spec, u_p, u_r))


def test_patient_batch_reproduces_all_pas_trajectories(pas_dir: Path) -> None:
    refs = [_traj(pas_dir, name) for name in TRAJ_FILES]
    u_p, u_r = _inputs(refs[0])
    for ref in refs[1:]:
        np.testing.assert_array_equal(_inputs(ref)[0], u_p)
        np.testing.assert_array_equal(_inputs(ref)[1], u_r)
    batch = PatientBatch([nominal_spec(covariates_of(name[5:])) for name in TRAJ_FILES])
    xp = [batch.x_propofol_ug_ml.copy()]
    xr = [batch.x_remifentanil_ng_ml.copy()]
    bis = [batch.bis.copy()]
    for k in range(len(u_p)):
        bis.append(batch.step(u_p[k], u_r[k]).copy())
        xp.append(batch.x_propofol_ug_ml.copy())
        xr.append(batch.x_remifentanil_ng_ml.copy())
    xp_all, xr_all, bis_all = np.array(xp), np.array(xr), np.array(bis)
    for j, ref in enumerate(refs):
        _check(ref, xp_all[:, j], xr_all[:, j], bis_all[:, j])
