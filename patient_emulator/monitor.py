"""BIS monitor model (PROTOCOL.md section 5), transport-free.

The patient model gives the BIS at the sampling time; the monitor turns it into what a BIS
monitor reports once per second of simulation time: quantised values in physical units, with
``None`` for "no value" (the protocol layer maps ``None`` to 0xFFFF). The model is
deterministic: measurement noise, if any, is added by the caller to the BIS it passes in.

Timing
    A sample is due at every whole second of simulation time. ``next_due_s`` tells when;
    ``sample`` refuses a time before it. A caller that skips due times (a coarse real-time tick)
    gets one sample, and the next is due at the next whole second after it (no catch-up burst).

Values (resolution as the wire: BIS, SQI, SR 0.1; EMG, SEF95, total power 0.01; rounded to
nearest, halves up)
    - BIS: the input plus the active artifacts' offsets, clipped to 0..100. ``None`` (and flag
      BIS_VALID clear) when SQI < 15 % or a lead is off (PROTOCOL.md 5); the rule is applied to
      the reported (quantised) SQI, so that a receiver can check it.
    - SQI: ``sqi_nominal_pct``, or the lowest SQI of the active artifacts; 0 when a lead is off.
    - Suppression ratio, % (a simple inverse of the published relation BIS ~ 50 - SR/2 for
      SR > 40 %, Rampil, Anesthesiology 1998;89:980-1002): 0 for BIS >= 40, 4 (40 - BIS) for
      30 <= BIS < 40 (a linear bridge chosen here), 100 - 2 BIS below 30.
    - Burst count per min: round(120 s (1 - s)) with s = SR/100 (0 without suppression and at
      isoelectric EEG, at most 30 per min).
    - EMG (70-110 Hz power), dB: 26 + 0.2 BIS (about 45 dB awake, 36 dB at BIS 50).
    - SEF95, Hz: 5 + 0.2 BIS (about 24 Hz awake, 15 Hz at BIS 50).
    - Total power, dB: 75 - 0.15 BIS - 0.2 SR (60 dB awake, 67.5 dB at BIS 50, lower again in
      burst suppression).
    These are illustrative shapes, monotone in the depth of anaesthesia, computed from the
    clipped BIS before quantisation; no controller uses them.
    - Impedance, ohm: ``impedance_ohm`` or the value of the latest impedance check that began.
    With a lead off, every value but SQI (0) and the burst count (0: its u8 field has no "no
    value") is ``None``, and the flags say LEAD_OFF.

Smoothing and processing delay (off by default: the induction study's ideal monitor)
    A real monitor reports, every second, the index averaged over its smoothing window, and
    that index trails the EEG by its processing time. With ``smoothing_s`` = S and
    ``delay_s`` = D (whole seconds), the BIS reported at t is the mean of the BIS inputs of the
    S samples at t - D - S + 1 .. t - D (before the first sample: the first input, i.e. the
    awake patient the monitor was started on). Measurement noise, passed in with the input, is
    smoothed with it; artifacts' offsets are added after. Figures of :data:`BIS_VISTA`:
    S = 15 s, the BIS Vista's default smoothing rate (the BIS monitors offer 15 and 30 s: "the
    time over which the BIS value is averaged", Philips IntelliVue and Medtronic BIS Advance
    operator's manuals), and D = 20 s, so that the total lag D + (S - 1)/2 = 27 s is close to
    the 30 +- 19 s measured from the predicted BIS during induction with propofol and
    remifentanil in 45 patients (Ferreira AL, Mendes JG, Nunes CS, Amorim P. Braz J Anesthesiol
    2019;69:377-82), against the manufacturer's 5-10 s, and within the 14-155 s of Pilge S et
    al. (Anesthesiology 2006;104:488-94).

Fault hooks (``inject``), each over [start_s, end_s)
    :class:`LeadOff`, :class:`Artifact` (an SQI, e.g. 10 %, and an additive BIS offset; flag
    ARTIFACT) and :class:`ImpedanceCheck` (flag IMPEDANCE_CHECK; the measured impedance is
    reported from its start on). Overlapping artifacts: the lowest SQI, the offsets summed.
"""

from __future__ import annotations

import itertools
import math
from collections import deque
from dataclasses import dataclass

from protocols.errors import TivaHilError
from protocols.frames import BisFlags
from protocols.units import round_half_up

#: BIS is invalid below this SQI, % (PROTOCOL.md 5).
SQI_VALID_MIN_PCT = 15.0
#: Output period, s.
SAMPLE_PERIOD_S = 1.0
#: The largest value a u16 field can carry that is not "no value" (0xFFFF).
U16_VALUE_MAX = 0xFFFE
#: Limits of the smoothing window and of the processing delay, s.
SMOOTHING_MAX_S = 120
DELAY_MAX_S = 300


class MonitorError(TivaHilError, ValueError):
    """Invalid monitor input (names the field, the limit and the value)."""


#: No flag set.
NO_FLAGS = BisFlags(0)
#: BIS_VALID as a plain int (a test on the hot path without IntFlag arithmetic)
_BIS_VALID_BIT = int(BisFlags.BIS_VALID)


def _quantise(x: float, step_per_unit: int) -> float:
    """Round to 1/step_per_unit, nearest, halves up (the scaled value is first rounded to 9
    decimals, so that 47.15 is 47.2 although 47.15 * 10 is 471.49999999999994)."""
    return round_half_up(x * step_per_unit) / step_per_unit


def _check_range(name: str, value: float, lo: float, hi: float, unit: str) -> None:
    if not math.isfinite(value):
        raise MonitorError(f"{name}: must be finite, got {value!r}")
    if value < lo:
        raise MonitorError(f"{name}: {value} is below the minimum {lo} {unit}")
    if value > hi:
        raise MonitorError(f"{name}: {value} exceeds the maximum {hi} {unit}")


def _check_interval(start_s: float, end_s: float) -> None:
    if not math.isfinite(start_s):
        raise MonitorError(f"start_s: must be finite, got {start_s!r}")
    if math.isnan(end_s) or end_s <= start_s:
        raise MonitorError(f"end_s: {end_s} must be after start_s {start_s} s")


@dataclass(frozen=True)
class LeadOff:
    """An electrode is off over [start_s, end_s) (``end_s`` may be ``math.inf``)."""

    start_s: float
    end_s: float = math.inf

    def __post_init__(self) -> None:
        _check_interval(self.start_s, self.end_s)


@dataclass(frozen=True)
class Artifact:
    """Artifacts over [start_s, end_s): SQI becomes ``sqi_pct`` and ``bis_offset`` is added."""

    start_s: float
    end_s: float
    sqi_pct: float = 10.0
    bis_offset: float = 0.0

    def __post_init__(self) -> None:
        _check_interval(self.start_s, self.end_s)
        _check_range("sqi_pct", self.sqi_pct, 0.0, 100.0, "%")
        _check_range("bis_offset", self.bis_offset, -100.0, 100.0, "")


@dataclass(frozen=True)
class ImpedanceCheck:
    """An impedance check over [start_s, end_s) measuring ``impedance_ohm``."""

    start_s: float
    end_s: float
    impedance_ohm: int

    def __post_init__(self) -> None:
        _check_interval(self.start_s, self.end_s)
        _check_range("impedance_ohm", self.impedance_ohm, 0, U16_VALUE_MAX, "ohm")


Fault = LeadOff | Artifact | ImpedanceCheck


@dataclass(frozen=True)
class MonitorConfig:
    """SQI without artifacts (%), the electrode impedance before any check (ohm), and the
    smoothing window and processing delay of the index (whole s; 0 and 0: the input as it is,
    see the module docstring)."""

    sqi_nominal_pct: float = 95.0
    impedance_ohm: int = 3000
    smoothing_s: int = 0
    delay_s: int = 0

    def __post_init__(self) -> None:
        _check_range("sqi_nominal_pct", self.sqi_nominal_pct, 0.0, 100.0, "%")
        _check_range("impedance_ohm", self.impedance_ohm, 0, U16_VALUE_MAX, "ohm")
        for name, high in (("smoothing_s", SMOOTHING_MAX_S), ("delay_s", DELAY_MAX_S)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int):
                raise MonitorError(f"{name}: must be a whole number of s, got {value!r}")
            _check_range(name, value, 0, high, "s")

    @property
    def lag_s(self) -> float:
        """The mean lag of the reported index behind its input, s: D + (S - 1)/2."""
        return self.delay_s + max(self.smoothing_s - 1, 0) / 2.0


#: A BIS Vista as the maintenance scenario models it (module docstring: sources).
BIS_VISTA = MonitorConfig(smoothing_s=15, delay_s=20)


@dataclass(frozen=True)
class BisSample:
    """One second's output of the monitor (BIS_PROC1..3 content, physical units)."""

    t_s: float
    bis: float | None
    sqi_pct: float
    suppression_ratio_pct: float | None
    emg_db: float | None
    sef95_hz: float | None
    total_power_db: float | None
    flags: BisFlags
    burst_count_per_min: int
    impedance_ohm: int | None

    @property
    def bis_valid(self) -> bool:
        return bool(int(self.flags) & _BIS_VALID_BIT)


def suppression_ratio_pct(bis: float) -> float:
    """The model's suppression ratio (%) at a BIS (unquantised; see the module docstring)."""
    if bis >= 40.0:
        return 0.0
    if bis >= 30.0:
        return 4.0 * (40.0 - bis)
    return 100.0 - 2.0 * bis


class BisMonitor:
    """A BIS monitor sampled once per second of simulation time.

    Parameters
    ----------
    config:
        Nominal SQI and impedance.
    t0_s:
        Simulation time at power-on, s; the first sample is due at the first whole second at or
        after it.
    """

    def __init__(self, config: MonitorConfig | None = None, t0_s: float = 0.0) -> None:
        if not math.isfinite(t0_s):
            raise MonitorError(f"t0_s: must be finite, got {t0_s!r}")
        self._config = MonitorConfig() if config is None else config
        self._next_due_s = float(math.ceil(t0_s))
        self._faults: list[Fault] = []
        c = self._config
        #: the inputs of the latest D + S samples (smoothing and delay only)
        self._inputs: deque[float] | None = (
            deque(maxlen=c.delay_s + max(c.smoothing_s, 1)) if c.smoothing_s or c.delay_s else None
        )
        #: the reported SQI without an artifact (the config is frozen: quantised once)
        self._sqi_nominal = _quantise(c.sqi_nominal_pct, 10)

    @property
    def config(self) -> MonitorConfig:
        return self._config

    @property
    def next_due_s(self) -> float:
        """Simulation time of the next sample, s."""
        return self._next_due_s

    @property
    def faults(self) -> tuple[Fault, ...]:
        return tuple(self._faults)

    def is_due(self, t_s: float) -> bool:
        """True if a sample is due at ``t_s``."""
        return t_s >= self._next_due_s

    def inject(self, fault: Fault) -> None:
        """Schedule a fault (see the module docstring)."""
        if not isinstance(fault, LeadOff | Artifact | ImpedanceCheck):
            raise MonitorError(f"fault: must be LeadOff, Artifact or ImpedanceCheck, got {fault!r}")
        self._faults.append(fault)

    def _active(self, t_s: float) -> list[Fault]:
        return [f for f in self._faults if f.start_s <= t_s < f.end_s]

    def _processed(self, bis: float) -> float:
        """The index the monitor reports for this input: delayed, then averaged. The history
        holds D + S inputs, oldest first: the window is its first S."""
        inputs = self._inputs
        assert inputs is not None and inputs.maxlen is not None
        if inputs:
            inputs.append(bis)
        else:  # the monitor starts on this input: its history is that value
            inputs.extend([bis] * inputs.maxlen)
        window = max(self._config.smoothing_s, 1)
        return math.fsum(itertools.islice(inputs, window)) / window

    def sample(self, t_s: float, bis: float) -> BisSample:
        """The monitor's output at ``t_s`` for the patient's BIS ``bis`` at that time.

        Raises :class:`MonitorError` if no sample is due at ``t_s``.
        """
        if not math.isfinite(t_s):
            raise MonitorError(f"t_s: must be finite, got {t_s!r}")
        if t_s < self._next_due_s:
            raise MonitorError(f"t_s: {t_s} is before the next sample, due at {self._next_due_s} s")
        if not math.isfinite(bis):
            raise MonitorError(f"bis: must be finite, got {bis!r}")
        self._next_due_s = float(math.floor(t_s)) + SAMPLE_PERIOD_S
        if self._inputs is not None:
            bis = self._processed(bis)

        flags = NO_FLAGS
        artifacts: list[Artifact] = []
        impedance: int | None = self._config.impedance_ohm
        if self._faults:  # (no fault scheduled: none of this applies, the common case)
            active = self._active(t_s)
            checks = [f for f in self._faults if isinstance(f, ImpedanceCheck) and f.start_s <= t_s]
            if checks:
                impedance = max(checks, key=lambda f: f.start_s).impedance_ohm
            if any(isinstance(f, ImpedanceCheck) for f in active):
                flags |= BisFlags.IMPEDANCE_CHECK
            artifacts = [f for f in active if isinstance(f, Artifact)]
            if artifacts:
                flags |= BisFlags.ARTIFACT
            if any(isinstance(f, LeadOff) for f in active):
                return BisSample(
                    t_s=t_s,
                    bis=None,
                    sqi_pct=0.0,
                    suppression_ratio_pct=None,
                    emg_db=None,
                    sef95_hz=None,
                    total_power_db=None,
                    flags=flags | BisFlags.LEAD_OFF,
                    burst_count_per_min=0,
                    impedance_ohm=None,
                )

        if artifacts:
            sqi = _quantise(
                min([self._config.sqi_nominal_pct, *(a.sqi_pct for a in artifacts)]), 10
            )
            bis += sum(a.bis_offset for a in artifacts)
        else:  # (the common case: the nominal SQI, no offset)
            sqi = self._sqi_nominal
        measured = min(max(bis, 0.0), 100.0)
        sr = suppression_ratio_pct(measured)
        s = sr / 100.0
        valid = sqi >= SQI_VALID_MIN_PCT
        if valid:  # (without a fault: no IntFlag arithmetic)
            flags = BisFlags.BIS_VALID if flags is NO_FLAGS else flags | BisFlags.BIS_VALID
        return BisSample(
            t_s=t_s,
            bis=_quantise(measured, 10) if valid else None,
            sqi_pct=sqi,
            suppression_ratio_pct=_quantise(sr, 10),
            emg_db=_quantise(26.0 + 0.2 * measured, 100),
            sef95_hz=_quantise(5.0 + 0.2 * measured, 100),
            total_power_db=_quantise(75.0 - 0.15 * measured - 0.2 * sr, 100),
            flags=flags,
            burst_count_per_min=math.floor(120.0 * s * (1.0 - s) + 0.5),
            impedance_ohm=impedance,
        )
