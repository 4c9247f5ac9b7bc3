"""The NMPC optimisation of the EKF+NMPC and multi-model MPC controllers (Aubouin-Pairault 2023).

One problem, solved every 2 s: find the N input pairs U_0..U_{N-1} (propofol mg/s,
remifentanil ug/s) that minimise

    J(U) = sum_{k=1..N} (y_ref - BIS(x_k))^2 + sum_{k=0..N-1} (U_k' R U_k)^2,
    x_{k+1} = A x_k + B U_k,   0 <= U_k <= u_max,

with x = [C1, C2, C3, Ce] of propofol then of remifentanil, A and B the patient's discrete
(zero-order-hold) PK and BIS the Bouillon surface with beta = 0 and E0 = Emax
(``patient_emulator.models.pd``), parametrised by theta = (C50p, C50r, gamma). The horizon is
N = Nu (the paper, section Controllers: quartic cost in the absolute
input, R = 10^0.6 diag(10, 1)).

Single shooting: the PK is linear, so x_k is affine in U and is built symbolically from the
parameter matrices; one compiled solver serves every patient and every MMPC model.

Two methods:

- ``"sqp"`` (the fast one): a Gauss-Newton SQP written for this problem (``nmpc_sqp.c``): the
  Hessian is the Gauss-Newton term of the tracking cost, 2 J_r' J_r, plus the exact Hessian of
  the quartic input term (both positive semi-definite) and a small Levenberg term; each QP,
  with bounds only, is solved exactly by a primal active-set method; an Armijo line search on
  J. CasADi generates C for the cost, its gradient, the Gauss-Newton weights and the impulse
  responses; they and the method are compiled into one library per structure with the system
  C compiler and cached on disk (``~/.cache/tiva-hil/casadi``); a process that finds the cached
  library loads it instead of compiling, and calls it through ctypes on fixed arrays. Without
  a compiler it falls back to CasADi's ``sqpmethod`` with DAQP, on CasADi's virtual machine,
  with the same Hessian (symbolic), and warns.
- ``"ipopt"`` (the reference): IPOPT with the exact Hessian at tolerance 1e-10.

Convergence is our judgement, not the solver's flag: the returned input is converged when the
KKT residual of the box-constrained problem, ``max |U - clip(U - grad J(U), 0, u_max)|`` (the
projected-gradient step; it is zero exactly at a KKT point), is at most
:data:`KKT_TOLERANCE` and everything returned is finite. (sqpmethod may stop on its step-size
or iteration limit at an accurate point, or declare success on its own measure.)

A zero warm start where the drug has virtually no effect (start of induction) is replaced by
a fixed fraction of u_max: there the Bouillon surface is flat, so U = 0 is a stationary point
of the cost (a maximum) that a descent method would not leave.

The compiled method replaced CasADi's ``sqpmethod`` with DAQP on the compiled functions, with
the same Hessian and stopping rule: it solves the same problems in as many iterations or fewer,
about 2.5x faster (``bench/bench_speed.py``), the closed loops' BIS the same to 1e-9.
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import hashlib
import math
import os
import shutil
import subprocess
import tempfile
import threading
import time
import warnings
from collections.abc import Callable, Iterator, Mapping
from dataclasses import astuple, dataclass
from pathlib import Path
from typing import Any, Literal

import casadi as ca
import numpy as np
import numpy.typing as npt

from patient_emulator.models.pd import NOMINAL_PD
from protocols.errors import TivaHilError

try:
    import fcntl
except ImportError:  # not POSIX: concurrent first compilations just duplicate work
    fcntl = None  # type: ignore[assignment]

FloatArray = npt.NDArray[np.float64]

#: States per drug (C1, C2, C3, Ce) and drugs (propofol, remifentanil).
N_STATES_PER_DRUG = 4
N_DRUGS = 2

#: Stated tolerance of the convergence judgement: the inf-norm of the projected-gradient step
#: of the cost (BIS^2 per input unit). The cost gradient is of order 1e2..1e4 during induction.
KKT_TOLERANCE = 1e-6

#: Lower floor of the interaction term I = Ce_p/C50p + Ce_r/C50r inside the model. It keeps
#: I^gamma and its derivatives finite at I = 0 (gamma < 1 has an infinite slope there); it
#: changes BIS by less than 1e-13 (97.4 * (1e-20)^0.78).
INTERACTION_FLOOR = 1e-20

#: Levenberg term added to the SQP Hessian (BIS^2 per input unit squared): it makes the QP
#: strictly convex and well conditioned (the input term's Hessian vanishes at U = 0, and the
#: last inputs barely move the predicted BIS; DAQP then returns bound violations of 1e-7). It
#: does not move the solution, only damps the step in directions flatter than itself.
HESSIAN_REGULARISATION = 1e-3

#: IPOPT reference tolerance (on the unscaled problem).
IPOPT_TOLERANCE = 1e-10

#: A zero warm start from a state whose free response stays within this many BIS points of E0
#: (virtually no drug effect, as at the start of induction) is replaced by this fraction of
#: u_max: near I = 0 the Bouillon surface is flat (dBIS/dI = 0 at I = 0 for gamma > 1), so
#: U = 0 is there a stationary point (a maximum) or, just off it, a very slow start.
_NO_EFFECT_BIS = 1.0
_NO_DRUG_START_FRACTION = 0.1

_SQP_MAX_ITER = 100
_IPOPT_MAX_ITER = 3000
_N_PARAMETERS = 2 * (N_STATES_PER_DRUG * N_STATES_PER_DRUG + N_STATES_PER_DRUG) + 3 + 8 + 1


class NmpcInputError(TivaHilError, ValueError):
    """An input of :meth:`NmpcSolver.solve` is malformed or not finite (names field and value)."""


@dataclass(frozen=True)
class NmpcStructure:
    """What the compiled solver depends on (one compiled solver per structure).

    Attributes
    ----------
    ts_s : float
        Sampling time in s (the PK matrices passed to :meth:`NmpcSolver.solve` must be the
        zero-order hold at this sampling time).
    horizon : int
        Prediction and control horizon N = Nu, in samples.
    r_weight : tuple of float
        Diagonal of R (propofol per (mg/s)^2, remifentanil per (ug/s)^2).
    u_max : tuple of float
        Upper input bounds: propofol in mg/s, remifentanil in ug/s.
    """

    ts_s: float = 2.0
    horizon: int = 30
    r_weight: tuple[float, float] = (10**0.6 * 10, 10**0.6 * 1)
    u_max: tuple[float, float] = (6.67, 16.67)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.ts_s) and self.ts_s > 0.0):
            raise ValueError(f"ts_s: must be finite and > 0 s, got {self.ts_s!r}")
        if not (isinstance(self.horizon, int) and 1 <= self.horizon <= 1000):
            raise ValueError(f"horizon: must be an integer in [1, 1000], got {self.horizon!r}")
        for name in ("r_weight", "u_max"):
            value = getattr(self, name)
            if len(value) != N_DRUGS or not all(math.isfinite(v) and v > 0.0 for v in value):
                raise ValueError(f"{name}: must be {N_DRUGS} finite values > 0, got {value!r}")
            object.__setattr__(self, name, tuple(float(v) for v in value))


@dataclass(frozen=True)
class SolveResult:
    """One NMPC solve.

    Attributes
    ----------
    u : ndarray, shape (N, 2)
        Optimal inputs [propofol mg/s, remifentanil ug/s], within the bounds.
    predicted_bis : ndarray, shape (N,)
        BIS(x_1..x_N) under ``u``.
    status : str
        The solver's own return status text.
    converged : bool
        Our judgement: ``kkt_residual <= KKT_TOLERANCE`` and everything finite.
    kkt_residual : float
        Inf-norm of the projected-gradient step of the cost at ``u`` (BIS^2 per input unit).
    iterations : int
        Solver iterations.
    solve_time_s : float
        Wall time of the solver call (monotonic clock), in s.
    cost : float
        J(u), in BIS^2.
    """

    u: FloatArray
    predicted_bis: FloatArray
    status: str
    converged: bool
    kkt_residual: float
    iterations: int
    solve_time_s: float
    cost: float


# ---------------------------------------------------------------------------------------------
# The problem, symbolically
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Symbolic:
    """The problem as CasADi SX expressions of the inputs w and the parameters p."""

    w: ca.SX  # decision variables, U row-major: [u0p, u0r, u1p, u1r, ...]
    p: ca.SX  # parameters, in the order of _pack_parameters
    cost: ca.SX
    bis: ca.SX  # BIS(x_1..x_N)
    impulse: ca.SX  # g_p[0..N-1] then g_r[0..N-1], functions of p alone
    weight: ca.SX  # 2 BIS'(I_k)^2, k = 1..N
    hessian: ca.SX  # Gauss-Newton tracking term + exact input term (+ regularisation)


def _symbolic(structure: NmpcStructure, with_hessian: bool = True) -> _Symbolic:
    """Build the problem; ``with_hessian=False`` skips the SQP Hessian (IPOPT builds its own)."""
    n = structure.horizon
    ns = N_STATES_PER_DRUG
    w = ca.SX.sym("u", N_DRUGS * n)
    p = ca.SX.sym("p", _N_PARAMETERS)
    offset = 0

    def take(count: int) -> ca.SX:
        nonlocal offset
        part = p[offset : offset + count]
        offset += count
        return part

    a_mat = []
    b_vec = []
    for _drug in range(N_DRUGS):
        a_mat.append(ca.reshape(take(ns * ns), ns, ns))  # column-major, as packed
        b_vec.append(take(ns))
    c50 = (take(1), take(1))
    gamma = take(1)
    x = [take(ns), take(ns)]
    y_ref = take(1)
    assert offset == _N_PARAMETERS

    # Interaction I_k = Ce_p(x_k)/C50p + Ce_r(x_k)/C50r, k = 1..N: affine in U,
    # I = free response + sum_d G_d u_d with G_d lower-triangular Toeplitz of the scaled
    # effect-site impulse response g_d[m] = e_Ce' A_d^m B_d / C50_d.
    impulse: list[list[ca.SX]] = [[], []]
    interactions = []
    for k in range(n):
        total = ca.SX(0)
        for d in range(N_DRUGS):
            x[d] = ca.mtimes(a_mat[d], x[d]) + b_vec[d] * w[N_DRUGS * k + d]
            total += x[d][ns - 1] / c50[d]
        interactions.append(total)
    for d in range(N_DRUGS):
        response = b_vec[d]
        for _m in range(n):
            impulse[d].append(response[ns - 1] / c50[d])
            response = ca.mtimes(a_mat[d], response)
    interaction = ca.fmax(ca.vertcat(*interactions), INTERACTION_FLOOR)
    ig = interaction**gamma
    bis = NOMINAL_PD.e0 - NOMINAL_PD.emax * ig / (1.0 + ig)
    residuals = y_ref - bis

    r_weight = structure.r_weight
    q = [sum(r_weight[d] * w[N_DRUGS * k + d] ** 2 for d in range(N_DRUGS)) for k in range(n)]
    input_term = ca.sumsqr(ca.vertcat(*q))
    cost = ca.sumsqr(residuals) + input_term

    # Gauss-Newton Hessian of the tracking term, 2 J' J with J = dr/dU = -diag(BIS'(I)) G,
    # built entry by entry on the upper triangle (the lower one reuses the same expressions):
    # H[(i, a), (j, b)] = 2 sum_{k >= max(i, j)} BIS'(I_k)^2 g_a[k - i] g_b[k - j].
    # dBIS/dI = -Emax gamma I^(gamma - 1) / (1 + I^gamma)^2
    slope = NOMINAL_PD.emax * gamma * ig / (interaction * (1.0 + ig) ** 2)
    weight = [2.0 * slope[k] ** 2 for k in range(n)]
    nw = N_DRUGS * n
    hessian = ca.SX.zeros(nw, nw)
    impulses = ca.vertcat(*impulse[0], *impulse[1])
    weights = ca.vertcat(*weight)
    if not with_hessian:
        return _Symbolic(w, p, cost, bis, impulses, weights, hessian)
    scaled = [
        [[weight[k] * impulse[a][k - i] for k in range(i, n)] for i in range(n)]
        for a in range(N_DRUGS)
    ]
    for i in range(n):
        for j in range(i, n):
            for a in range(N_DRUGS):
                for b in range(N_DRUGS):
                    row, col = N_DRUGS * i + a, N_DRUGS * j + b
                    if row > col:
                        continue
                    # scaled[a][i][k - i] = weight[k] g_a[k - i]
                    entry = sum(scaled[a][i][k - i] * impulse[b][k - j] for k in range(j, n))
                    hessian[row, col] = entry
                    hessian[col, row] = entry
    # Exact Hessian of sum_k q_k^2, q_k = U_k' R U_k: 8 (R U_k)(R U_k)' + 4 q_k R per block.
    for k in range(n):
        ru = [r_weight[d] * w[N_DRUGS * k + d] for d in range(N_DRUGS)]
        for a in range(N_DRUGS):
            for b in range(N_DRUGS):
                extra = 8.0 * ru[a] * ru[b]
                if a == b:
                    extra += 4.0 * q[k] * r_weight[a] + HESSIAN_REGULARISATION
                hessian[N_DRUGS * k + a, N_DRUGS * k + b] += extra
    return _Symbolic(w, p, cost, bis, impulses, weights, hessian)


def _functions(sym: _Symbolic, u_max: tuple[float, float], native: bool) -> dict[str, ca.Function]:
    """The solver's oracle functions and the evaluation function, as CasADi SX functions.

    ``native``: those of the compiled method (``nmpc_sqp.c``): ``nmpc_fgw`` (cost, gradient and
    the Gauss-Newton weights), ``nmpc_f`` (cost) and ``nmpc_impulse`` (the scaled effect-site
    impulse responses, of the parameters alone), from which it assembles the Hessian itself.
    Otherwise those of CasADi's ``sqpmethod`` (the uncompiled fallback): ``nmpc_fg``,
    ``nmpc_jac_fg`` and ``nmpc_hess_lag`` (the symbolic Hessian, ``sym`` built with it).

    ``nmpc_eval`` (both) takes the solver's raw x, clips it to the bounds and returns one vector
    (cheaper to fetch than several): [cost, KKT residual, U (2N), gradient (2N),
    BIS(x_1..x_N)] at the clipped U. The KKT residual is only meaningful when the whole vector
    is finite (C's fmin/fmax drop NaNs), which the caller checks.
    """
    w, p = sym.w, sym.p
    nw = w.numel()
    grad = ca.gradient(sym.cost, w)
    upper = np.tile(np.asarray(u_max), nw // N_DRUGS)
    at_solution = ca.Function("at_solution", [w, p], [sym.cost, grad, sym.bis])
    u = ca.fmin(ca.fmax(w, 0.0), upper)
    cost_u, grad_u, bis_u = at_solution(u, p)
    kkt = ca.mmax(ca.fabs(u - ca.fmin(ca.fmax(u - grad_u, 0.0), upper)))
    evaluation = ca.Function(
        "nmpc_eval", [w, p], [ca.vertcat(cost_u, kkt, u, grad_u, bis_u)], ["x", "p"], ["out"]
    )
    if native:
        return {
            "nmpc_fgw": ca.Function("nmpc_fgw", [w, p], [sym.cost, grad, sym.weight]),
            "nmpc_f": ca.Function("nmpc_f", [w, p], [sym.cost]),
            "nmpc_impulse": ca.Function("nmpc_impulse", [p], [sym.impulse]),
            "nmpc_eval": evaluation,
        }
    lam_f = ca.SX.sym("lam_f")
    lam_g = ca.SX.sym("lam_g", 0, 1)
    empty = ca.SX(0, 1)
    return {
        "nmpc_fg": ca.Function("nmpc_fg", [w, p], [sym.cost, empty], ["x", "p"], ["f", "g"]),
        "nmpc_jac_fg": ca.Function(
            "nmpc_jac_fg",
            [w, p],
            [sym.cost, grad, empty, ca.SX(0, nw)],
            ["x", "p"],
            ["f", "grad_f_x", "g", "jac_g_x"],
        ),
        "nmpc_hess_lag": ca.Function(
            "nmpc_hess_lag",
            [w, p, lam_f, lam_g],
            [ca.densify(lam_f * sym.hessian)],
            ["x", "p", "lam_f", "lam_g"],
            ["hess_gamma_x_x"],
        ),
        "nmpc_eval": evaluation,
    }


# ---------------------------------------------------------------------------------------------
# Compilation and the on-disk cache
# ---------------------------------------------------------------------------------------------


#: The compiled method, built into each library with the generated functions.
_METHOD_C = Path(__file__).with_name("nmpc_sqp.c")


def default_cache_dir() -> Path:
    """``$XDG_CACHE_HOME/tiva-hil/casadi`` (``~/.cache/tiva-hil/casadi`` by default)."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "tiva-hil" / "casadi"


def _cache_key(structure: NmpcStructure) -> str:
    """Hash of the structure, the CasADi version and this module's source (the formulation)."""
    digest = hashlib.sha256()
    digest.update(repr(astuple(structure)).encode())
    digest.update(ca.CasadiMeta.version().encode())
    digest.update(Path(__file__).read_bytes())
    digest.update(_METHOD_C.read_bytes())
    return digest.hexdigest()[:20]


@contextlib.contextmanager
def _exclusive(lock_path: Path) -> Iterator[None]:
    """Hold an exclusive advisory lock on ``lock_path`` (POSIX; a no-op without fcntl)."""
    lock_path.parent.mkdir(parents=True, exist_ok=True)
    with open(lock_path, "a") as handle:
        if fcntl is not None:
            fcntl.flock(handle, fcntl.LOCK_EX)
        yield


def _compile(functions: dict[str, ca.Function], horizon: int, library: Path, compiler: str) -> None:
    """Generate C for the functions and compile them with the method (``nmpc_sqp.c``) into
    ``library`` (atomic replace)."""
    library.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=library.parent) as tmp_name:
        tmp = Path(tmp_name)
        generator = ca.CodeGenerator("nmpc.c", {"with_header": False})
        for function in functions.values():
            generator.add(function)
        generator.generate(tmp_name + os.sep)
        tmp_library = tmp / library.name

        def run(*args: str) -> None:
            subprocess.run([compiler, *args], check=True, capture_output=True, text=True)

        # the generated straight-line code: -O1 is as fast as -O2 (measured) and compiles in
        # half the time; the method's loops are compiled with -O3 (vectorised)
        run("-O1", "-fPIC", "-c", "-o", str(tmp / "nmpc.o"), str(tmp / "nmpc.c"))
        run("-O3", "-fPIC", "-c", f"-DTIVA_N={horizon}", "-o", str(tmp / "sqp.o"), str(_METHOD_C))
        run("-shared", "-o", str(tmp_library), str(tmp / "nmpc.o"), str(tmp / "sqp.o"), "-lm")
        os.replace(tmp_library, library)


# ---------------------------------------------------------------------------------------------
# The solver
# ---------------------------------------------------------------------------------------------


class _InPlace:
    """A CasADi function evaluated in place on fixed numpy arrays (``Function.buffer``).

    This skips the conversion of every argument and result to CasADi matrices, which costs
    about 30 us per call from Python; unset inputs of the function are zero.
    """

    def __init__(
        self, function: ca.Function, inputs: list[FloatArray], outputs: list[FloatArray]
    ) -> None:
        self.inputs = inputs
        self.outputs = outputs
        self._buffer, self._evaluate = function.buffer()
        # CasADi's own two-argument form (the buffer's size from the memoryview); its stubs
        # know only the three-argument one, which crashes here
        for i, arr in enumerate(inputs):
            self._buffer.set_arg(i, memoryview(arr))  # type: ignore[call-arg, arg-type]
        for i, arr in enumerate(outputs):
            self._buffer.set_res(i, memoryview(arr))  # type: ignore[call-arg, arg-type]

    def __call__(self) -> None:
        self._evaluate()

    def stats(self) -> dict[str, Any]:
        return dict(self._buffer.stats())


#: Status texts of the compiled method's return codes (``nmpc_sqp.c``).
_NATIVE_STATUS = {
    0: "converged",
    1: "iteration limit",
    2: "line search failed",
    3: "not finite",
    4: "Hessian not positive definite",
    5: "workspace too small",
    6: "QP working-set change limit",
}


class _Native:
    """The compiled method (``nmpc_sqp.c``) and ``nmpc_eval`` of one library, through ctypes.

    Every call takes the addresses of the solver's fixed numpy arrays, bound once: no
    conversion of arguments or results per call.
    """

    def __init__(self, library: Path, horizon: int) -> None:
        lib = ctypes.CDLL(str(library))
        pointer, real = ctypes.c_void_p, ctypes.c_double
        lib.tiva_nmpc_horizon.restype = ctypes.c_longlong
        lib.tiva_nmpc_work_size.restype = ctypes.c_longlong
        built_for = int(lib.tiva_nmpc_horizon())
        if built_for != horizon:
            raise RuntimeError(f"built for horizon {built_for}, not {horizon}")
        lib.tiva_nmpc_solve.restype = ctypes.c_int
        lib.tiva_nmpc_solve.argtypes = [pointer] * 5 + [real, real, ctypes.c_int]
        lib.tiva_nmpc_solve.argtypes += [pointer] * 3 + [ctypes.c_longlong]
        lib.tiva_nmpc_eval.restype = ctypes.c_int
        lib.tiva_nmpc_eval.argtypes = [pointer] * 4
        lib.tiva_nmpc_hessian.restype = ctypes.c_int
        lib.tiva_nmpc_hessian.argtypes = [pointer] * 3 + [real] + [pointer] * 2
        self.lib = lib
        self.work = np.zeros(int(lib.tiva_nmpc_work_size()))


def _address(arr: FloatArray) -> int:
    return int(arr.ctypes.data)


class NmpcSolver:
    """A compiled NMPC solver for one :class:`NmpcStructure`, serving any patient and model.

    Parameters
    ----------
    structure : NmpcStructure
        Horizon, weights and bounds.
    method : {"sqp", "ipopt"}
        ``"sqp"``: the compiled Gauss-Newton SQP of ``nmpc_sqp.c`` (fast; CasADi's
        ``sqpmethod`` with DAQP where nothing can be compiled). ``"ipopt"``: IPOPT with the
        exact Hessian at tolerance 1e-10 (the reference).
    cache_dir : Path, optional
        Where compiled libraries are kept (default :func:`default_cache_dir`).
    solver_options : mapping, optional
        For ``"sqp"``: ``max_iter`` (default 100) and ``tol``, the KKT residual at which it
        stops (default ``KKT_TOLERANCE / 10``). For ``"ipopt"``: CasADi ``nlpsol`` options
        merged over the defaults, e.g. ``{"ipopt": {...}}``. (Tests and tuning; the defaults
        are the product.)

    Attributes
    ----------
    library_path : Path or None
        The compiled library in use (None for IPOPT or the uncompiled fallback).
    compiled_here : bool
        True if this instance compiled the library, False if it loaded it from the cache.

    Notes
    -----
    A solver keeps no state between solves (the warm start is an argument), so one instance
    can serve many controllers. Its calls work in place on preallocated arrays; a lock
    serialises concurrent :meth:`solve` calls on one instance.
    """

    def __init__(
        self,
        structure: NmpcStructure,
        method: Literal["sqp", "ipopt"] = "sqp",
        cache_dir: Path | None = None,
        solver_options: Mapping[str, Any] | None = None,
    ) -> None:
        if method not in ("sqp", "ipopt"):
            raise ValueError(f"method: expected 'sqp' or 'ipopt', got {method!r}")
        self.structure = structure
        self.method = method
        self.library_path: Path | None = None
        self.compiled_here = False
        n = structure.horizon
        nw = N_DRUGS * n
        self._lbx = np.zeros(nw)
        self._ubx = np.tile(np.asarray(structure.u_max), n)
        # the method's inputs x0, p, lbx, ubx and its output x; the evaluation's input x, p
        # and its one output. Both read the same parameter array.
        self._w0 = np.zeros(nw)
        self._p = np.zeros(_N_PARAMETERS)
        self._x = np.zeros(nw)
        self._out = np.zeros(2 + 2 * nw + n)
        self._lock = threading.Lock()
        #: the PK arrays whose values are in self._p (see _pack)
        self._packed_model: tuple[Any, ...] | None = None
        self._native: _Native | None = None
        self._evaluate: Callable[[], object]
        if method == "sqp":
            options = {"max_iter": _SQP_MAX_ITER, "tol": KKT_TOLERANCE / 10.0}
            unknown = sorted(set(solver_options or {}) - set(options))
            if unknown:
                raise ValueError(
                    f"solver_options: {unknown} are not options of the 'sqp' method, "
                    f"expected some of {sorted(options)}"
                )
            options.update(solver_options or {})
            loaded = self._load_or_compile(structure, cache_dir)
            if isinstance(loaded, _Native):
                self._native = loaded
                self._r_weight = np.asarray(structure.r_weight, dtype=float)
                self._info = np.zeros(1)  # the iterations
                work = loaded.work
                self._native_solve = functools.partial(
                    loaded.lib.tiva_nmpc_solve,
                    *map(_address, (self._w0, self._p, self._lbx, self._ubx, self._r_weight)),
                    HESSIAN_REGULARISATION,
                    float(options["tol"]),
                    int(options["max_iter"]),
                    *map(_address, (self._x, self._info, work)),
                    work.size,
                )
                self._evaluate = functools.partial(
                    loaded.lib.tiva_nmpc_eval, *map(_address, (self._x, self._p, self._out, work))
                )
            else:
                evaluation = loaded["nmpc_eval"]
                solver = ca.nlpsol(
                    "nmpc_sqp",
                    "sqpmethod",
                    loaded["nmpc_fg"],
                    {
                        "jac_fg": loaded["nmpc_jac_fg"],
                        "hess_lag": loaded["nmpc_hess_lag"],
                        "qpsol": "daqp",
                        "qpsol_options": {"error_on_fail": False},
                        "max_iter": int(options["max_iter"]),
                        "tol_du": float(options["tol"]),
                        "tol_pr": float(options["tol"]),
                        "print_header": False,
                        "print_iteration": False,
                        "print_status": False,
                        "print_time": False,
                        "error_on_fail": False,
                        "no_nlp_grad": True,
                        "calc_lam_p": False,
                        "calc_lam_x": False,
                        "calc_f": False,
                        "calc_g": False,
                    },
                )
        else:
            sym = _symbolic(structure, with_hessian=False)
            evaluation = _functions(sym, structure.u_max, native=True)["nmpc_eval"]
            solver = ca.nlpsol(
                "nmpc_ipopt",
                "ipopt",
                {"x": sym.w, "p": sym.p, "f": sym.cost},
                {
                    "ipopt": {
                        "tol": IPOPT_TOLERANCE,
                        "max_iter": _IPOPT_MAX_ITER,
                        "print_level": 0,
                        "sb": "yes",
                        "bound_relax_factor": 0.0,
                        # unscaled: IPOPT's gradient-based objective scaling (x 1e-2 and less
                        # here) loosened its tolerance to KKT residuals of 3e-7
                        "nlp_scaling_method": "none",
                    },
                    "print_time": False,
                    "error_on_fail": False,
                    "calc_lam_p": False,
                    **(solver_options or {}),
                },
            )
        if self._native is None:  # a CasADi nlpsol
            inputs = [self._w0, self._p, self._lbx, self._ubx]
            self._solver_call = _InPlace(solver, inputs, [self._x])
            self._evaluate = _InPlace(evaluation, [self._x, self._p], [self._out])
        if method == "sqp":
            self._warm_up()

    def _warm_up(self) -> None:
        """One solve of a made-up problem, so that the first real solve does not pay for
        loading the library's code and the solver's first allocations (~3 ms)."""
        n = self.structure.horizon
        a = np.diag([0.99, 0.99, 0.99, 0.98])
        a[3, 0] = 0.02
        b = np.array([0.2, 0.0, 0.0, 0.002])
        self.solve(
            ad_propofol=a,
            bd_propofol=b,
            ad_remifentanil=a,
            bd_remifentanil=b,
            theta=NOMINAL_PD.theta,
            x0=np.full(N_DRUGS * N_STATES_PER_DRUG, 1e-3),
            y_ref=50.0,
            u_warm=np.zeros((n, N_DRUGS)),
        )

    def _load_or_compile(
        self, structure: NmpcStructure, cache_dir: Path | None
    ) -> _Native | dict[str, ca.Function]:
        """The compiled method of the cached library (compiled first if absent or unloadable),
        or, where nothing can be compiled, the uncompiled functions of ``sqpmethod``."""
        library = (cache_dir or default_cache_dir()) / f"nmpc_{_cache_key(structure)}.so"
        broken = False
        if library.exists():
            try:
                return self._load(library)
            except (OSError, RuntimeError) as exc:  # e.g. a library built elsewhere: again
                broken = True
                warnings.warn(
                    f"nmpc solver: cannot load {library} ({exc}); compiling it again",
                    RuntimeWarning,
                    stacklevel=3,
                )
        compiler = shutil.which(os.environ.get("CC", "gcc")) or shutil.which("cc")
        if compiler is None:
            warnings.warn(
                "nmpc solver: no C compiler (gcc/cc) found; using CasADi's sqpmethod on "
                "uncompiled functions, several times slower",
                RuntimeWarning,
                stacklevel=3,
            )
            return _functions(_symbolic(structure), structure.u_max, native=False)
        try:
            # Processes starting together (a parallel study) compile once: the others wait
            # here, then find the library.
            with _exclusive(library.with_suffix(".lock")):
                if library.exists() and not broken:
                    return self._load(library)
                native = _functions(_symbolic(structure, with_hessian=False), structure.u_max, True)
                _compile(native, structure.horizon, library, compiler)
        except (OSError, subprocess.CalledProcessError) as exc:
            detail = getattr(exc, "stderr", "") or str(exc)
            warnings.warn(
                f"nmpc solver: compiling {library} with {compiler} failed ({detail}); "
                "using CasADi's sqpmethod on uncompiled functions, several times slower",
                RuntimeWarning,
                stacklevel=3,
            )
            return _functions(_symbolic(structure), structure.u_max, native=False)
        self.compiled_here = True
        return self._load(library)

    def _load(self, library: Path) -> _Native:
        native = _Native(library, self.structure.horizon)
        self.library_path = library
        return native

    # -----------------------------------------------------------------------------------------

    def _pack(self, values: tuple[Any, ...]) -> None:
        """Write the parameter vector into ``self._p`` (under the lock).

        The PK part (40 values) is the same at every step of a controller: when the four PK
        arrays are the very objects of the previous call and frozen (read-only numpy arrays
        owning their data, as :class:`controllers.ekf.InternalModel` holds them), it is kept
        and only theta, x0 and y_ref are written, with the checks of
        :func:`_pack_parameters` (anything unusual goes through it, for its errors).
        """
        model, (theta, x0, y_ref) = values[:4], values[4:]
        cached = self._packed_model
        if (
            cached is not None
            and model[0] is cached[0]
            and model[1] is cached[1]
            and model[2] is cached[2]
            and model[3] is cached[3]
            and type(theta) is tuple
            and len(theta) == 3
            and type(x0) is np.ndarray
            and x0.shape == (N_DRUGS * N_STATES_PER_DRUG,)
            and type(y_ref) is float
        ):
            p = self._p
            try:
                p[_THETA_SLICE] = theta
            except (TypeError, ValueError):  # not numbers: the full path names the field
                pass
            else:
                p[_X0_SLICE] = x0
                p[_Y_REF_INDEX] = y_ref
                if math.isfinite(p[_STEP_SLICE].sum()) and min(theta) > 0.0:
                    return
        self._packed_model = None  # the full path may stop half-way
        _pack_parameters(values, self._p)
        if all(_frozen(a) for a in model):
            self._packed_model = model

    def solve(
        self,
        *,
        ad_propofol: npt.ArrayLike,
        bd_propofol: npt.ArrayLike,
        ad_remifentanil: npt.ArrayLike,
        bd_remifentanil: npt.ArrayLike,
        theta: tuple[float, float, float],
        x0: npt.ArrayLike,
        y_ref: float,
        u_warm: npt.ArrayLike,
    ) -> SolveResult:
        """Solve the NMPC problem from state ``x0``, warm started at ``u_warm``.

        Parameters
        ----------
        ad_propofol, ad_remifentanil : array_like, shape (4, 4)
            Discrete PK state matrices (zero-order hold at ``structure.ts_s``).
        bd_propofol, bd_remifentanil : array_like, shape (4,)
            Discrete PK input vectors (ug/mL per mg/s, ng/mL per ug/s).
        theta : (float, float, float)
            C50p in ug/mL, C50r in ng/mL, gamma; all > 0.
        x0 : array_like, shape (8,)
            [C1, C2, C3, Ce] of propofol (ug/mL) then of remifentanil (ng/mL).
        y_ref : float
            BIS reference.
        u_warm : array_like, shape (N, 2)
            Initial guess (clipped to the bounds), e.g. the shifted previous solution.

        Raises
        ------
        NmpcInputError
            If an input has the wrong shape or is not finite (or theta not > 0).
        """
        n = self.structure.horizon
        nw = N_DRUGS * n
        warm = np.asarray(u_warm, dtype=float)
        if warm.shape != (n, N_DRUGS):
            raise NmpcInputError(f"u_warm: expected shape {(n, N_DRUGS)}, got {warm.shape}")
        if not all_finite(warm):
            row, col = np.argwhere(~np.isfinite(warm))[0]
            raise NmpcInputError(
                f"u_warm: must be finite, got {warm[row, col]!r} at row {row}, column {col}"
            )
        values = (ad_propofol, bd_propofol, ad_remifentanil, bd_remifentanil, theta, x0, y_ref)
        with self._lock:
            self._pack(values)
            # np.clip's floats at a fraction of its cost
            np.minimum(
                np.maximum(warm.reshape(-1), self._lbx, out=self._w0), self._ubx, out=self._w0
            )
            if self._w0.max() == 0.0:
                # The free response (U = 0) is what the evaluation of x = 0 predicts.
                self._x.fill(0.0)
                self._evaluate()
                free_bis_min = self._out[2 + 2 * nw :].min()
                no_effect = NOMINAL_PD.e0 - _NO_EFFECT_BIS
                if free_bis_min > no_effect and float(self._p[_Y_REF_INDEX]) < no_effect:
                    np.multiply(self._ubx, _NO_DRUG_START_FRACTION, out=self._w0)
            if self._native is not None:
                t0 = time.perf_counter()
                code = self._native_solve()
                solve_time_s = time.perf_counter() - t0
                status = _NATIVE_STATUS.get(code, f"code {code}")
                iterations = int(self._info[0])
            else:
                t0 = time.perf_counter()
                self._solver_call()
                solve_time_s = time.perf_counter() - t0
                stats = self._solver_call.stats()
                status = str(stats.get("return_status", "unknown"))
                iterations = int(stats.get("iter_count", -1))
            raw_finite = all_finite(self._x)
            self._evaluate()
            out = self._out.copy()
        # out = [cost, kkt, U (nw), gradient (nw), BIS (n)], at U = clip(x, 0, u_max)
        finite = raw_finite and all_finite(out)
        kkt = float(out[1]) if finite else math.inf
        return SolveResult(
            u=out[2 : 2 + nw].reshape(n, N_DRUGS),
            predicted_bis=out[2 + 2 * nw :],
            status=status,
            converged=finite and kkt <= KKT_TOLERANCE,
            kkt_residual=kkt,
            iterations=iterations,
            solve_time_s=solve_time_s,
            cost=float(out[0]),
        )


#: The parameter vector's fields (name, shape), in the order _symbolic unpacks them.
_PARAMETER_FIELDS: tuple[tuple[str, tuple[int, ...]], ...] = (
    ("ad_propofol", (N_STATES_PER_DRUG, N_STATES_PER_DRUG)),
    ("bd_propofol", (N_STATES_PER_DRUG,)),
    ("ad_remifentanil", (N_STATES_PER_DRUG, N_STATES_PER_DRUG)),
    ("bd_remifentanil", (N_STATES_PER_DRUG,)),
    ("theta", (3,)),
    ("x0", (N_DRUGS * N_STATES_PER_DRUG,)),
    ("y_ref", ()),
)
_THETA_SLICE = slice(40, 43)
_X0_SLICE = slice(43, 51)
_Y_REF_INDEX = 51
#: what changes from step to step: theta, x0, y_ref
_STEP_SLICE = slice(40, 52)
assert sum(math.prod(shape) for _name, shape in _PARAMETER_FIELDS) == _N_PARAMETERS
_THETA_NAMES = ("c50p_ug_ml", "c50r_ng_ml", "gamma")


def all_finite(values: FloatArray) -> bool:
    """Whether every value is finite: a finite sum means so (one inf or NaN makes the sum inf
    or NaN), and a sum that overflows falls to the element-wise check."""
    return math.isfinite(values.sum()) or bool(np.isfinite(values).all())


def _frozen(value: object) -> bool:
    """A float numpy array whose values cannot change: read-only and owning its data."""
    return (
        type(value) is np.ndarray
        and value.dtype == np.float64
        and not value.flags.writeable
        and value.base is None
    )


def _pack_parameters(values: tuple[Any, ...], out: FloatArray) -> None:
    """Write the parameter vector (matrices column-major) into ``out``, refusing bad shapes,
    non-finite values and theta <= 0 with an error that names the field."""
    offset = 0
    for (name, shape), value in zip(_PARAMETER_FIELDS, values, strict=True):
        arr = np.asarray(value, dtype=float)
        if arr.shape != shape:
            raise NmpcInputError(f"{name}: expected shape {shape}, got {arr.shape}")
        size = arr.size
        out[offset : offset + size] = arr.reshape(-1, order="F")
        offset += size
    if not np.isfinite(out).all():
        offset = 0
        for name, shape in _PARAMETER_FIELDS:
            size = math.prod(shape)
            part = out[offset : offset + size]
            offset += size
            if not np.isfinite(part).all():
                shown = part.tolist() if part.size > 1 else float(part[0])
                raise NmpcInputError(f"{name}: must be finite, got {shown}")
    if out[_THETA_SLICE].min() <= 0.0:
        for name, value in zip(_THETA_NAMES, out[_THETA_SLICE], strict=True):
            if value <= 0.0:
                raise NmpcInputError(f"theta.{name}: must be > 0, got {float(value)!r}")


__all__ = [
    "KKT_TOLERANCE",
    "NmpcInputError",
    "NmpcSolver",
    "NmpcStructure",
    "SolveResult",
    "default_cache_dir",
]
