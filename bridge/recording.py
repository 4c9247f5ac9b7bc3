"""Session recordings in rerun: one recording per session, one ``.rrd`` file per process.

Both processes of a session (the patient emulator and the controller) log into the same rerun
recording: application id :data:`APPLICATION_ID` and a recording id derived from the session
folder (:func:`session_recording_id`), so the viewer merges ``emulator.rrd`` and
``controller.rrd`` into one recording. Each process writes its own file in the session folder
(:data:`protocols.session.RRD_FILES`), streams live to a viewer over rerun's gRPC sink
(``--connect URL``, loopback addresses only), or both (:class:`RecordingOptions`).
``tiva-hil replay`` writes a third file with its own recording id: the session as rebuilt from
the CAN log.

Timelines: :data:`SIM_TIMELINE` (simulation time, a duration) and :data:`WALL_TIMELINE` (wall
time, a timestamp: the epoch read once when the recorder opens, advanced by the monotonic clock,
so it never jumps back and the two processes' timelines compare to within a clock read). rerun's
own ``log_tick`` and ``log_time`` timelines are off.

Logging is per step: a record as its type describes it (:meth:`SessionRecorder.log_record`,
the processes' ``EmulatorRecord`` and ``ControllerStep``), by entity path or by keyword, and
events (:meth:`SessionRecorder.log_event`). Scalars are buffered and sent as columns
(``send_columns``) every ``flush_every_steps`` steps or ``flush_interval_s`` of wall time,
on :meth:`SessionRecorder.flush` and on close; events, pump states and solver status changes
are logged at once. Unbatched mode (``batched=False``) logs every scalar with ``log`` instead
(the benchmark's baseline). A value of ``None`` (no measurement, not applicable to this
controller) logs no row.

Every exit path closes the file so that it verifies and holds every completed step: the
recorder is a context manager, an ``atexit`` hook closes every open recorder, and
:func:`install_exit_handlers` installs SIGTERM and SIGINT handlers that flush every recorder and
then chain to the handler that was there before (the process's own, or Python's
``KeyboardInterrupt`` for SIGINT); where SIGTERM had its default action, the handler closes
every recorder and raises ``SystemExit(143)``. A signal that arrives while a step is being
logged is handled when that call returns, so a step is either wholly recorded or not at all.
The recorder is meant to be used from one thread (the process's loop).

Entity paths (the constants below, for the blueprint and the tests; the records' ``ENTITIES``,
which the replay maps frames with, name the same)::

    bis/true  bis/measured  bis/filtered  bis/reference  bis/target_band     BIS (0-100)
      (reference: the MPC's internal, offset-corrected one; target_band: 40, 45, 50, 55, 60)
    monitor/bis  monitor/sqi_pct  monitor/bis_valid                          the monitor's output
    patient/propofol/{ce,cp}_ug_ml  patient/remifentanil/{ce,cp}_ng_ml       concentrations
    rates/propofol/{delivered,commanded}_mg_s                                drug rates
    rates/remifentanil/{delivered,commanded}_ug_s
    pumps/<drug>/{delivered,commanded,reported}_ml_h  pumps/<drug>/alarms    the pumps
    pumps/<drug>/state (StateChange)  pumps/<drug>/volume_infused_ml
    theta/{c50p_ug_ml,c50r_ng_ml,gamma}/{true,estimate}                      PD parameters
    mmpc/model_index  mmpc/criterion (45 series)                              model selection
    controller/predicted_bis (N series: +1..+N steps)  controller/step_time_ms
    controller/solver_status (StateChange)
    events/{emulator,controller,replay} (TextLog)
"""

from __future__ import annotations

import argparse
import atexit
import functools
import ipaddress
import math
import signal
import threading
import time
import uuid
import warnings
import weakref
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import Any, Final, Literal
from urllib.parse import urlparse

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from protocols.frames import PumpAlarm
from protocols.session import RRD_FILES

__all__ = [
    "APPLICATION_ID",
    "BIS_GUIDE_LINES",
    "BIS_TARGET_BAND",
    "DEFAULT_CONNECT_URL",
    "DEFAULT_FLUSH_EVERY_STEPS",
    "DEFAULT_FLUSH_INTERVAL_S",
    "SIM_TIMELINE",
    "WALL_TIMELINE",
    "Paths",
    "RecordingOptions",
    "SessionRecorder",
    "Side",
    "add_recording_arguments",
    "check_connect_url",
    "default_blueprint",
    "install_exit_handlers",
    "pump_paths",
    "session_recording_id",
]

#: rerun application id of every tiva-hil recording
APPLICATION_ID: Final = "tiva-hil"
#: simulation time, a duration timeline
SIM_TIMELINE: Final = "sim_time"
#: wall time, a timestamp timeline (epoch once, then the monotonic clock)
WALL_TIMELINE: Final = "wall_time"
#: buffered scalars are sent, and their writing to the file started, every this many steps
#: (and on flush and close) ...
DEFAULT_FLUSH_EVERY_STEPS: Final = 100
#: ... or when this much wall time (s) has passed since the last send
DEFAULT_FLUSH_INTERVAL_S: Final = 1.0
#: rerun's default gRPC URL of a viewer on this machine
DEFAULT_CONNECT_URL: Final = "rerun+http://127.0.0.1:9876/proxy"
#: the BIS band of general anaesthesia (its edges are among :data:`BIS_GUIDE_LINES`)
BIS_TARGET_BAND: Final = (40.0, 60.0)

Side = Literal["emulator", "controller", "replay"]
_SIDES: Final = tuple(RRD_FILES)
_TEXT_LEVELS: Final = ("TRACE", "DEBUG", "INFO", "WARN", "ERROR", "CRITICAL")
#: namespace of the recording ids derived from session folders (a fixed, arbitrary UUID)
_NAMESPACE: Final = uuid.UUID("5d0c7a4e-3b1f-4c55-9a57-0e8b2f6a9c31")
#: how long a flush waits for the sinks, s: a file takes milliseconds; a live viewer that is
#: not there must not hold a process's exit for long
_FILE_FLUSH_TIMEOUT_S: Final = 10.0
_LIVE_FLUSH_TIMEOUT_S: Final = 2.0
_URL_SCHEMES: Final = ("rerun", "rerun+http", "rerun+https")
_DRUGS: Final = ("propofol", "remifentanil")
#: SupervisorEvent kinds logged as warnings
_WARN_EVENTS: Final = frozenset(
    {"bis-hold", "rate-clamped", "pump-alarm", "command-not-acknowledged", "device-emcy"}
)


class Paths:
    """Entity paths of a session recording (see the module docstring)."""

    BIS_TRUE: Final = "bis/true"
    BIS_MEASURED: Final = "bis/measured"
    BIS_FILTERED: Final = "bis/filtered"
    BIS_REFERENCE: Final = "bis/reference"
    BIS_TARGET_BAND: Final = "bis/target_band"
    MONITOR_BIS: Final = "monitor/bis"
    MONITOR_SQI_PCT: Final = "monitor/sqi_pct"
    MONITOR_BIS_VALID: Final = "monitor/bis_valid"
    CE_PROPOFOL_UG_ML: Final = "patient/propofol/ce_ug_ml"
    CP_PROPOFOL_UG_ML: Final = "patient/propofol/cp_ug_ml"
    CE_REMIFENTANIL_NG_ML: Final = "patient/remifentanil/ce_ng_ml"
    CP_REMIFENTANIL_NG_ML: Final = "patient/remifentanil/cp_ng_ml"
    DELIVERED_PROPOFOL_MG_S: Final = "rates/propofol/delivered_mg_s"
    COMMANDED_PROPOFOL_MG_S: Final = "rates/propofol/commanded_mg_s"
    DELIVERED_REMIFENTANIL_UG_S: Final = "rates/remifentanil/delivered_ug_s"
    COMMANDED_REMIFENTANIL_UG_S: Final = "rates/remifentanil/commanded_ug_s"
    THETA_C50P_TRUE: Final = "theta/c50p_ug_ml/true"
    THETA_C50P_ESTIMATE: Final = "theta/c50p_ug_ml/estimate"
    THETA_C50R_TRUE: Final = "theta/c50r_ng_ml/true"
    THETA_C50R_ESTIMATE: Final = "theta/c50r_ng_ml/estimate"
    THETA_GAMMA_TRUE: Final = "theta/gamma/true"
    THETA_GAMMA_ESTIMATE: Final = "theta/gamma/estimate"
    MODEL_INDEX: Final = "mmpc/model_index"
    CRITERION: Final = "mmpc/criterion"
    PREDICTED_BIS: Final = "controller/predicted_bis"
    STEP_TIME_MS: Final = "controller/step_time_ms"
    SOLVER_STATUS: Final = "controller/solver_status"
    EVENTS: Final = "events"

    @staticmethod
    def events(source: str) -> str:
        """TextLog entity of one source ("emulator", "controller", "replay")."""
        return f"events/{source}"


@dataclass(frozen=True)
class _PumpPaths:
    delivered_ml_h: str
    commanded_ml_h: str
    reported_ml_h: str
    state: str
    alarms: str
    volume_infused_ml: str
    syringe_remaining_ml: str


@functools.cache
def pump_paths(drug: str) -> _PumpPaths:
    """Entity paths of the pump of ``drug`` ("propofol" or "remifentanil")."""
    if drug not in _DRUGS:
        raise ValueError(f"drug: {drug!r} is not one of {list(_DRUGS)}")
    base = f"pumps/{drug}"
    return _PumpPaths(
        delivered_ml_h=f"{base}/delivered_ml_h",
        commanded_ml_h=f"{base}/commanded_ml_h",
        reported_ml_h=f"{base}/reported_ml_h",
        state=f"{base}/state",
        alarms=f"{base}/alarms",
        volume_infused_ml=f"{base}/volume_infused_ml",
        syringe_remaining_ml=f"{base}/syringe_remaining_ml",
    )


# series names, colours and widths, logged once (static) by the side that owns the entity.
# Mid-tone colours read on the viewer's light and dark themes alike; where two series overlay
# (true and measured BIS without noise), the one below is wide and translucent, the one above
# thin, so both show.
Rgba = tuple[int, int, int, int]
_BLUE: Final[Rgba] = (31, 119, 180, 255)
_BLUE_WIDE: Final[Rgba] = (31, 119, 180, 120)
_ORANGE: Final[Rgba] = (230, 115, 0, 255)
_GREEN: Final[Rgba] = (44, 160, 44, 255)
_RED: Final[Rgba] = (214, 39, 40, 255)
_PURPLE: Final[Rgba] = (148, 103, 189, 255)
_BROWN: Final[Rgba] = (140, 86, 75, 255)
_PINK: Final[Rgba] = (227, 119, 194, 255)
_GREY: Final[Rgba] = (127, 127, 127, 255)
_GREY_WIDE: Final[Rgba] = (127, 127, 127, 150)
_OLIVE: Final[Rgba] = (158, 150, 30, 255)
_CYAN: Final[Rgba] = (23, 190, 207, 255)
#: the BIS guide lines logged on ``bis/target_band`` (one multi-series entity): the 40..60 band
#: of general anaesthesia, the 45..55 band and the target 50 of the induction study
BIS_GUIDE_LINES: Final = (40.0, 45.0, 50.0, 55.0, 60.0)
_GUIDE_NAMES: Final = (
    "band 40-60: 40",
    "band 45-55: 45",
    "target 50",
    "band 45-55: 55",
    "band 40-60: 60",
)
_GUIDE_COLORS: Final[tuple[Rgba, ...]] = (
    (205, 150, 30, 255),
    (110, 175, 110, 255),
    (20, 120, 20, 255),
    (110, 175, 110, 255),
    (205, 150, 30, 255),
)


@dataclass(frozen=True)
class _Lines:
    """How one scalar entity's series are drawn: a name, colour and width per series."""

    names: tuple[str, ...]
    colors: tuple[Rgba, ...]
    widths: tuple[float, ...] = ()

    def archetype(self) -> rr.SeriesLines:
        widths = list(self.widths) or [1.5] * len(self.names)
        return rr.SeriesLines(names=list(self.names), colors=list(self.colors), widths=widths)


def _one(name: str, color: Rgba, width: float = 1.5) -> _Lines:
    return _Lines((name,), (color,), (width,))


_STYLE: Final[dict[str, _Lines]] = {
    Paths.BIS_TRUE: _one("BIS true (patient)", _BLUE_WIDE, 5.0),
    Paths.BIS_MEASURED: _one("BIS measured (monitor)", _ORANGE, 1.5),
    Paths.BIS_FILTERED: _one("BIS filtered (controller)", _PURPLE),
    Paths.BIS_REFERENCE: _one("MPC internal reference (offset-corrected, not the target)", _GREY),
    Paths.BIS_TARGET_BAND: _Lines(_GUIDE_NAMES, _GUIDE_COLORS, (1.0, 1.0, 2.0, 1.0, 1.0)),
    Paths.MONITOR_BIS: _one("monitor BIS", _ORANGE),
    Paths.MONITOR_SQI_PCT: _one("SQI %", _GREEN),
    Paths.MONITOR_BIS_VALID: _one("BIS valid", _GREY),
    Paths.CE_PROPOFOL_UG_ML: _one("Ce propofol ug/mL", _BLUE, 2.0),
    Paths.CP_PROPOFOL_UG_ML: _one("Cp propofol ug/mL", _CYAN),
    Paths.CE_REMIFENTANIL_NG_ML: _one("Ce remifentanil ng/mL", _RED, 2.0),
    Paths.CP_REMIFENTANIL_NG_ML: _one("Cp remifentanil ng/mL", _PINK),
    Paths.DELIVERED_PROPOFOL_MG_S: _one("propofol delivered mg/s (pump)", _GREY_WIDE, 4.0),
    Paths.COMMANDED_PROPOFOL_MG_S: _one("propofol commanded mg/s", _BLUE),
    Paths.DELIVERED_REMIFENTANIL_UG_S: _one("remifentanil delivered ug/s (pump)", _GREY_WIDE, 4.0),
    Paths.COMMANDED_REMIFENTANIL_UG_S: _one("remifentanil commanded ug/s", _RED),
    Paths.THETA_C50P_TRUE: _one("C50p true (patient) ug/mL", _GREY_WIDE, 4.0),
    Paths.THETA_C50P_ESTIMATE: _one("C50p estimate (controller) ug/mL", _BLUE),
    Paths.THETA_C50R_TRUE: _one("C50r true (patient) ng/mL", _GREY_WIDE, 4.0),
    Paths.THETA_C50R_ESTIMATE: _one("C50r estimate (controller) ng/mL", _RED),
    Paths.THETA_GAMMA_TRUE: _one("gamma true (patient)", _GREY_WIDE, 4.0),
    Paths.THETA_GAMMA_ESTIMATE: _one("gamma estimate (controller)", _GREEN),
    Paths.MODEL_INDEX: _one("selected model (index 0..44)", _PURPLE),
    Paths.STEP_TIME_MS: _one("step time ms", _GREY),
}
for _drug, _color in zip(_DRUGS, (_BLUE, _RED), strict=True):
    _p = pump_paths(_drug)
    _STYLE[_p.delivered_ml_h] = _one(f"{_drug} delivered mL/h", _GREY_WIDE, 4.0)
    _STYLE[_p.commanded_ml_h] = _one(f"{_drug} commanded mL/h", _color)
    _STYLE[_p.reported_ml_h] = _one(f"{_drug} reported mL/h", _OLIVE)
    _STYLE[_p.alarms] = _one(f"{_drug} alarm bits", _color)
    _STYLE[_p.volume_infused_ml] = _one(f"{_drug} infused mL", _color)
    _STYLE[_p.syringe_remaining_ml] = _one(f"{_drug} syringe mL", _BROWN)
#: the pump states' colours in the state timeline: infusing is the normal state (green), an
#: alarm is red
_PUMP_STATES: Final = rr.StateConfiguration(
    values=["INFUSING", "STOPPED", "BOLUS", "ALARM"],
    labels=["INFUSING", "STOPPED", "BOLUS", "ALARM"],
    colors=[(60, 160, 90, 255), (150, 150, 150, 255), (31, 119, 180, 255), (214, 39, 40, 255)],
)
_STATE_STYLE: Final = {pump_paths(d).state: _PUMP_STATES for d in _DRUGS}


# ------------------------------------------------------------------------------------------------
# identity, options


def session_recording_id(session_dir: Path) -> str:
    """The recording id of a session: a UUID derived from the session folder's resolved path,
    the same in every process that opens the same folder."""
    return str(uuid.uuid5(_NAMESPACE, str(Path(session_dir).resolve())))


def _replay_recording_id(source: Path) -> str:
    return str(uuid.uuid5(_NAMESPACE, "replay:" + str(Path(source).resolve())))


def check_connect_url(url: str) -> str:
    """Refuse a viewer URL that is not rerun's gRPC proxy on a loopback address.

    Raises
    ------
    ValueError
        Naming the part of the URL that is wrong (scheme, host or path) and its value.
    """
    parsed = urlparse(url)
    if parsed.scheme not in _URL_SCHEMES:
        raise ValueError(
            f"connect_url: scheme {parsed.scheme!r} of {url!r} is not one of {list(_URL_SCHEMES)}"
        )
    host = parsed.hostname or ""
    loopback = host == "localhost"
    if not loopback:
        try:
            loopback = ipaddress.ip_address(host).is_loopback
        except ValueError:
            loopback = False
    if not loopback:
        raise ValueError(
            f"connect_url: host {host!r} of {url!r} is not a loopback address "
            "(127.0.0.0/8, ::1 or localhost); recordings stay on this machine"
        )
    if parsed.path != "/proxy":
        raise ValueError(f"connect_url: path {parsed.path!r} of {url!r} must be '/proxy'")
    return url


@dataclass(frozen=True)
class RecordingOptions:
    """Where a process's recording goes and how it is sent.

    Attributes
    ----------
    write_file
        Write the process's ``.rrd`` in the session folder (the default).
    connect_url
        Also (or only, with ``write_file=False``) stream live to the viewer at this gRPC URL
        (:data:`DEFAULT_CONNECT_URL` for a viewer on this machine); loopback only.
    flush_every_steps
        Send the buffered scalars every this many steps (>= 1) ...
    flush_interval_s
        ... or at the first step this long (wall time, s, > 0) after the last send, whichever
        comes first: a live viewer lags at most about this much behind a real-time session.
    batched
        Buffer scalars and send them as columns (True), or log each at once (False).
    write_through
        At each send, start rerun's writing of what it has batched (not waited for), so that
        what a killed process had sent is in its file (True, the default).
    """

    write_file: bool = True
    connect_url: str | None = None
    flush_every_steps: int = DEFAULT_FLUSH_EVERY_STEPS
    flush_interval_s: float = DEFAULT_FLUSH_INTERVAL_S
    batched: bool = True
    write_through: bool = True

    def __post_init__(self) -> None:
        if not self.write_file and self.connect_url is None:
            raise ValueError("write_file: False with no connect_url leaves the recording nowhere")
        if self.connect_url is not None:
            check_connect_url(self.connect_url)
        n = self.flush_every_steps
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ValueError(f"flush_every_steps: must be an integer >= 1, got {n!r}")
        if not (math.isfinite(self.flush_interval_s) and self.flush_interval_s > 0.0):
            raise ValueError(
                f"flush_interval_s: must be finite and > 0 s, got {self.flush_interval_s!r}"
            )

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> RecordingOptions:
        """The options of :func:`add_recording_arguments`' arguments."""
        return cls(write_file=not args.no_rrd, connect_url=args.connect)


def add_recording_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--connect [URL]`` and ``--no-rrd`` (read back by
    :meth:`RecordingOptions.from_args`)."""
    group = parser.add_argument_group("rerun recording")
    group.add_argument(
        "--connect",
        nargs="?",
        const=DEFAULT_CONNECT_URL,
        default=None,
        metavar="URL",
        help=f"also stream live to a rerun viewer (default URL {DEFAULT_CONNECT_URL}; "
        "loopback addresses only)",
    )
    group.add_argument(
        "--no-rrd",
        action="store_true",
        help="do not write this process's .rrd in the session folder (needs --connect)",
    )


# ------------------------------------------------------------------------------------------------
# blueprint


def _series(
    name: str,
    origin: str,
    contents: str | list[str] | None = None,
    *,
    y_range: tuple[float, float] | None = None,
    legend: rrb.components.Corner2D | None = None,
) -> rrb.TimeSeriesView:
    return rrb.TimeSeriesView(
        name=name,
        origin=origin,
        contents=contents if contents is not None else "$origin/**",
        axis_x=_whole_session(),
        axis_y=None if y_range is None else rrb.ScalarAxis(range=y_range),
        plot_legend=None if legend is None else rrb.PlotLegend(corner=legend),
    )


def _whole_session() -> rrb.TimeAxis:
    """The whole session on the time axis, zoomed together with every other view."""
    every = rrb.TimeRangeBoundary.infinite()
    return rrb.TimeAxis(view_range=rr.TimeRange(start=every, end=every))


def _states(name: str, paths: list[str]) -> rrb.StateTimelineView:
    return rrb.StateTimelineView(name=name, origin="/", contents=paths, time_view=_whole_session())


#: the BIS the clinician reads: the patient's, the monitor's, the target and the bands (the
#: MPC's internal reference and filtered BIS are the engineer's)
_CLINICIAN_BIS: Final = [Paths.BIS_TRUE, Paths.BIS_MEASURED, Paths.BIS_TARGET_BAND]


def default_blueprint(active_tab: int = 0) -> rrb.Blueprint:
    """The layout sent with every recording (live and replayed): a clinician's tab (BIS with
    the target 50 and the labelled 45-55 and 40-60 bands, drug rates, propofol and
    remifentanil concentrations each on its own axis, pump states, events) and a control
    engineer's tab (BIS with the filtered BIS and the MPC's internal reference, C50p, C50r and
    gamma in their units against the patient's true values, the models' criterion and the
    selected model, the predicted BIS, solver status and step time, events), plus a devices
    tab (pump and monitor wire values). The clinician's legends sit in the corner the
    induction leaves free (BIS and rates fall: top right; concentrations rise: top left); the
    other views keep rerun's default (each legend is a few blueprint chunks more, and a
    ``--connect`` sink with no viewer yet buffers only so many before ``set_sinks`` waits).
    The time panel shows simulation time; ``active_tab`` is the tab shown first."""

    def events() -> rrb.TextLogView:  # a view lives in one container: one instance per tab
        return rrb.TextLogView(name="Events", origin="/events")

    left, right = rrb.components.Corner2D.LeftTop, rrb.components.Corner2D.RightTop
    pumps = [pump_paths(d) for d in _DRUGS]
    clinician = rrb.Vertical(
        _series(
            "BIS: patient, monitor, target 50",
            "/bis",
            _CLINICIAN_BIS,
            y_range=(0.0, 100.0),
            legend=right,
        ),
        rrb.Horizontal(
            _series("Propofol (mg/s)", "/rates/propofol", legend=right),
            _series("Remifentanil (ug/s)", "/rates/remifentanil", legend=right),
        ),
        rrb.Horizontal(
            _series("Propofol Ce, Cp (ug/mL)", "/patient/propofol", legend=left),
            _series("Remifentanil Ce, Cp (ng/mL)", "/patient/remifentanil", legend=left),
            _states("Pump states", [p.state for p in pumps]),
        ),
        events(),
        row_shares=[3, 2, 2, 2],
        name="Clinician",
    )
    engineer = rrb.Vertical(
        rrb.Horizontal(
            _series("BIS, filtered BIS, MPC internal reference", "/bis", y_range=(0.0, 100.0)),
            _series("Predicted BIS (+1..+N steps)", "/controller/predicted_bis"),
        ),
        rrb.Horizontal(
            _series("C50p (ug/mL): estimate vs true", "/theta/c50p_ug_ml"),
            _series("C50r (ng/mL): estimate vs true", "/theta/c50r_ng_ml"),
            _series("gamma: estimate vs true", "/theta/gamma"),
        ),
        rrb.Horizontal(
            _series("Criterion of every model", "/mmpc/criterion"),
            _series("Selected model (MMPC)", "/mmpc/model_index"),
            _series("Controller step time (ms)", "/controller/step_time_ms"),
        ),
        rrb.Horizontal(
            _states("Solver status", [Paths.SOLVER_STATUS]),
            events(),
        ),
        name="Control engineer",
    )
    devices = rrb.Vertical(
        rrb.Horizontal(
            *(
                _series(
                    f"{d} pump (mL/h)",
                    f"/pumps/{d}",
                    [p.delivered_ml_h, p.commanded_ml_h, p.reported_ml_h],
                )
                for d, p in zip(_DRUGS, pumps, strict=True)
            )
        ),
        rrb.Horizontal(
            _series(
                "Pump alarm bits, BIS valid",
                "/",
                [*(p.alarms for p in pumps), Paths.MONITOR_BIS_VALID],
            ),
            _series(
                "Volumes (mL)",
                "/pumps",
                [x for p in pumps for x in (p.volume_infused_ml, p.syringe_remaining_ml)],
            ),
        ),
        _series(
            "Monitor BIS and SQI (%)",
            "/monitor",
            [Paths.MONITOR_BIS, Paths.MONITOR_SQI_PCT],
            y_range=(0.0, 100.0),
        ),
        name="Devices",
    )
    return rrb.Blueprint(
        rrb.Tabs(clinician, engineer, devices, active_tab=active_tab),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(timeline=SIM_TIMELINE, state="collapsed"),
    )


# ------------------------------------------------------------------------------------------------
# exit paths (module-level: one process, any number of recorders)

_OPEN: weakref.WeakSet[SessionRecorder] = weakref.WeakSet()
_PREVIOUS_HANDLERS: dict[int, Any] = {}
_pending_signal: int | None = None


def _close_all() -> None:
    for recorder in list(_OPEN):
        recorder.close()


atexit.register(_close_all)


def _handle_signal(signum: int, frame: FrameType | None) -> None:
    global _pending_signal
    if any(r._busy for r in list(_OPEN)):
        _pending_signal = signum  # handled when the step being logged is complete
        return
    for recorder in list(_OPEN):
        recorder.flush()
    previous = _PREVIOUS_HANDLERS.get(signum)
    if callable(previous):
        previous(signum, frame)  # the process's own handler, or KeyboardInterrupt for SIGINT
        return
    _close_all()  # SIGTERM's default action would end the process without closing anything
    raise SystemExit(128 + signum)


def _run_pending_signal() -> None:
    global _pending_signal
    signum, _pending_signal = _pending_signal, None
    if signum is not None:
        _handle_signal(signum, None)


def install_exit_handlers(
    signals: Iterable[signal.Signals] = (signal.SIGTERM, signal.SIGINT),
) -> None:
    """Install the recording's SIGTERM and SIGINT handlers (idempotent; main thread only).

    Call it after the process has installed its own handlers: on a signal, every open
    recorder is flushed, then the previous handler runs (the process's own, or Python's
    ``KeyboardInterrupt`` for SIGINT), so the process ends as it would have, and its context
    managers or the ``atexit`` hook close the files. Where the previous action was the default
    (SIGTERM), every recorder is closed and ``SystemExit(128 + signum)`` is raised. An ignored
    signal stays ignored.

    Raises
    ------
    RuntimeError
        Called from another thread than the main thread (Python only allows handlers there).
    """
    if threading.current_thread() is not threading.main_thread():
        raise RuntimeError("install_exit_handlers: must be called from the main thread")
    for sig in signals:
        current = signal.getsignal(sig)
        if current is _handle_signal or current is signal.SIG_IGN:
            continue
        _PREVIOUS_HANDLERS[int(sig)] = current
        signal.signal(sig, _handle_signal)


# ------------------------------------------------------------------------------------------------
# the recorder


class _Buffer:
    """Rows of one scalar entity waiting to be sent: simulation and wall times (ns), values."""

    __slots__ = ("path", "sim_ns", "values", "wall_ns")

    def __init__(self, path: str) -> None:
        self.path = path
        self.sim_ns: list[int] = []
        self.wall_ns: list[int] = []
        self.values: list[float | Sequence[float]] = []


#: the Scalars component, built once
_SCALARS: Final = rr.Scalars.descriptor_scalars()


def _finite_time(name: str, value: float) -> float:
    t = float(value)
    if not (math.isfinite(t) and t >= 0.0):
        raise ValueError(f"{name}: must be finite and >= 0 s, got {value!r}")
    return t


def _state_name(state: object) -> str:
    name = getattr(state, "name", None)
    return str(name if name is not None else state)


#: the value of one scalar entity: a number, the numbers of a multi-series entity, or None
_Value = float | Sequence[float] | None
#: a record's field in uL, uL/h or s is logged in mL, mL/h or ms
_TO_ENTITY_UNIT: Final[dict[str, Callable[[float], float]]] = {
    "uL": lambda v: float(v) / 1000.0,
    "uL/h": lambda v: float(v) / 1000.0,
    "s": lambda v: float(v) * 1e3,
}
_THETA_TRUE: Final = (Paths.THETA_C50P_TRUE, Paths.THETA_C50R_TRUE, Paths.THETA_GAMMA_TRUE)


def _row(value: _Value) -> float | tuple[float, ...] | None:
    """The row of one scalar entity: a float, the floats of a multi-series entity, or None."""
    if value is None:
        return None
    if isinstance(value, Sequence) or (isinstance(value, np.ndarray) and value.ndim):
        return tuple(map(float, value))
    return float(value)


class SessionRecorder:
    """One process's part of a session recording (see the module docstring).

    Parameters
    ----------
    session_dir
        The session folder: it names the recording and receives the ``.rrd`` file.
    side
        "emulator", "controller" or "replay" (the file name and the events' source).
    options
        File and/or live viewer, batching.
    recording_id
        Override the recording id (default: :func:`session_recording_id` of the folder, and
        for the replay one derived from ``path``).
    path
        Override the file path (default ``session_dir / RRD_FILES[side]``).

    Examples
    --------
    >>> with SessionRecorder(session_dir, "controller") as rec:  # doctest: +SKIP
    ...     rec.log_controller_output(t_s, out.diagnostics, ...)
    """

    def __init__(
        self,
        session_dir: Path,
        side: Side,
        options: RecordingOptions | None = None,
        *,
        recording_id: str | None = None,
        path: Path | None = None,
    ) -> None:
        if side not in _SIDES:
            raise ValueError(f"side: {side!r} is not one of {list(_SIDES)}")
        self.options = options or RecordingOptions()
        self.side: Side = side
        self.session_dir = Path(session_dir)
        self.path: Path | None = None
        if self.options.write_file:
            self.path = Path(path) if path is not None else self.session_dir / RRD_FILES[side]
            self.path.parent.mkdir(parents=True, exist_ok=True)
        if recording_id is None:
            recording_id = (
                _replay_recording_id(self.path or self.session_dir)
                if side == "replay"
                else session_recording_id(self.session_dir)
            )
        self.recording_id = recording_id
        self._stream = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id)
        self._stream.set_log_tick_enabled(False)
        self._stream.set_log_time_enabled(False)
        sinks: list[Any] = []
        if self.path is not None:
            sinks.append(rr.FileSink(self.path))
        if self.options.connect_url is not None:
            sinks.append(rr.GrpcSink(self.options.connect_url))
        self._stream.set_sinks(*sinks, default_blueprint=default_blueprint())
        self._stream.send_recording_name(self.session_dir.resolve().name)
        self._epoch_ns = time.time_ns()
        self._monotonic_ns = time.monotonic_ns()
        self._buffers: dict[str, _Buffer] = {}
        self._last_state: dict[str, str] = {}
        self._last_alarms: dict[str, int] = {}
        self._steps_since_flush = 0
        self._last_send_ns = time.monotonic_ns()
        self._flush_interval_ns = round(self.options.flush_interval_s * 1e9)
        self.n_steps = 0
        self.n_dropped_after_close = 0
        self._busy = False
        self._closed = False
        self._sim_ns = 0
        self._wall_ns = 0
        _OPEN.add(self)

    # ------------------------------------------------------------------ context and closing

    def __enter__(self) -> SessionRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def closed(self) -> bool:
        return self._closed

    def flush(self) -> None:
        """Send every buffered scalar and wait until the sinks have it.

        A live viewer that does not take the data in time (not running, gone) is a
        ``RuntimeWarning`` naming its URL, not an error: the file still gets everything.
        """
        if self._closed:
            return
        live = self.options.connect_url is not None

        def body() -> None:
            self._send_buffers()
            try:
                self._stream.flush(
                    timeout_sec=_LIVE_FLUSH_TIMEOUT_S if live else _FILE_FLUSH_TIMEOUT_S
                )
            except RuntimeError as error:
                if not live:
                    raise
                warnings.warn(
                    f"connect_url {self.options.connect_url}: the viewer did not take the "
                    f"recording in time ({error}); the file, if any, has it all",
                    RuntimeWarning,
                    stacklevel=4,
                )

        self._guarded(body)

    def close(self) -> None:
        """Flush, then close the file (its footer is written: it verifies) and the live
        connection. Idempotent; logging afterwards is counted in ``n_dropped_after_close``."""
        if self._closed:
            return
        try:
            self.flush()
        finally:
            self._closed = True
            _OPEN.discard(self)
            self._stream.disconnect()

    # ------------------------------------------------------------------ step plumbing

    def _begin(self, t_s: float, wall_time_s: float | None) -> bool:
        """Set the row's times; False if the recorder is closed (the row is dropped)."""
        if self._closed:
            self.n_dropped_after_close += 1
            if self.n_dropped_after_close == 1:
                warnings.warn(
                    f"SessionRecorder({self.side}): logging after close is dropped",
                    RuntimeWarning,
                    stacklevel=3,
                )
            return False
        self._sim_ns = round(_finite_time("t_s", t_s) * 1e9)
        if wall_time_s is None:
            self._wall_ns = self._epoch_ns + (time.monotonic_ns() - self._monotonic_ns)
        else:
            self._wall_ns = round(_finite_time("wall_time_s", wall_time_s) * 1e9)
        if not self.options.batched:
            self._set_time()
        return True

    def _set_time(self) -> None:
        self._stream.set_time(SIM_TIMELINE, duration=np.timedelta64(self._sim_ns, "ns"))
        self._stream.set_time(WALL_TIMELINE, timestamp=np.datetime64(self._wall_ns, "ns"))

    def _style(self, path: str, value: float | Sequence[float]) -> None:
        if path in (Paths.CRITERION, Paths.PREDICTED_BIS) and not isinstance(value, float | int):
            n = len(value)
            names = (
                [f"model {i}" for i in range(n)]
                if path == Paths.CRITERION
                else [f"+{i + 1} steps" for i in range(n)]
            )
            self._stream.log(path, rr.SeriesLines(names=names), static=True)
            return
        style = _STYLE.get(path)
        if style is not None:
            self._stream.log(path, style.archetype(), static=True)

    def _scalar(self, path: str, value: float | Sequence[float] | None) -> None:
        if value is None:
            return
        buffer = self._buffers.get(path)
        if buffer is None:
            self._style(path, value)
            buffer = self._buffers[path] = _Buffer(path)
        if not self.options.batched:
            self._stream.log(path, rr.Scalars(value))
            return
        buffer.sim_ns.append(self._sim_ns)
        buffer.wall_ns.append(self._wall_ns)
        buffer.values.append(value)

    def _state(self, path: str, state: object) -> None:
        """A StateChange on ``path`` when ``state`` differs from the last one logged."""
        if state is None:
            return
        name = _state_name(state)
        last = self._last_state.get(path)
        if last == name:
            return
        if last is None and path in _STATE_STYLE:
            self._stream.log(path, _STATE_STYLE[path], static=True)
        self._last_state[path] = name
        if self.options.batched:
            self._set_time()
        self._stream.log(path, rr.StateChange(state=name))

    def _alarm_event(self, path: str, alarms: int) -> None:
        """A TextLog when the bits of ``pumps/<drug>/alarms`` change (WARN if any bit but "not
        operational")."""
        if self._last_alarms.get(path, 0) == alarms:
            return
        self._last_alarms[path] = alarms
        names = "|".join(a.name or "" for a in PumpAlarm(alarms)) or "none"
        level = "WARN" if alarms & ~int(PumpAlarm.NOT_OPERATIONAL) else "INFO"
        self._set_time()
        drug = path.split("/")[1]
        self._stream.log(
            Paths.events(self.side), rr.TextLog(f"{drug} pump alarms: {names}", level=level)
        )

    def _end_step(self) -> None:
        self.n_steps += 1
        self._steps_since_flush += 1
        if self.options.batched and (
            self._steps_since_flush >= self.options.flush_every_steps
            or time.monotonic_ns() - self._last_send_ns >= self._flush_interval_ns
        ):
            self._send_buffers()
            if self.options.write_through:
                # start writing what rerun batches now (not waited for): what reached the file
                # survives a kill of the process, which has no chance to write a footer
                self._stream.flush(timeout_sec=0)

    def _send_buffers(self) -> None:
        """One ``send_columns`` per entity; the time columns are built once for every entity
        logged at the same steps (most of them)."""
        self._steps_since_flush = 0
        self._last_send_ns = time.monotonic_ns()
        times: dict[tuple[tuple[int, ...], tuple[int, ...]], list[rr.TimeColumn]] = {}
        for buffer in self._buffers.values():
            if not buffer.values:
                continue
            key = (tuple(buffer.sim_ns), tuple(buffer.wall_ns))
            values = buffer.values
            buffer.sim_ns, buffer.wall_ns, buffer.values = [], [], []
            indexes = times.get(key)
            if indexes is None:
                indexes = times[key] = [
                    rr.TimeColumn(SIM_TIMELINE, duration=np.array(key[0], dtype="timedelta64[ns]")),
                    rr.TimeColumn(
                        WALL_TIMELINE, timestamp=np.array(key[1], dtype="datetime64[ns]")
                    ),
                ]
            if isinstance(values[0], float | int):
                column = rr.ComponentColumn(
                    _SCALARS, rr.components.ScalarBatch(np.asarray(values, dtype=np.float64))
                )
            else:
                lengths = [len(v) for v in values]  # type: ignore[arg-type]
                flat = np.concatenate([np.asarray(v, dtype=np.float64) for v in values])
                column = rr.ComponentColumn(
                    _SCALARS, rr.components.ScalarBatch(flat), lengths=lengths
                )
            self._stream.send_columns(buffer.path, indexes=indexes, columns=[column])

    def _guarded(self, body: Callable[[], None]) -> None:
        self._busy = True
        try:
            body()
        finally:
            self._busy = False
            if _pending_signal is not None:
                _run_pending_signal()

    # ------------------------------------------------------------------ public logging

    def log_values(
        self,
        t_s: float,
        scalars: Mapping[str, _Value],
        *,
        states: Mapping[str, object] | None = None,
        alarms: Mapping[str, int] | None = None,
        wall_time_s: float | None = None,
    ) -> None:
        """Log the step at simulation time ``t_s`` (s) by entity path (``None``: no row):
        ``scalars`` (a number, or the numbers of a multi-series entity), ``states`` (pump
        states and solver status: ``protocols.PumpState``, any object with a ``name``, or a
        string; a StateChange when one changes) and PUMP_STATUS ``alarms`` bits on
        ``pumps/<drug>/alarms`` (a scalar, and an event when they change: WARN when a bit other
        than "not operational" is set). ``wall_time_s``: s since the epoch (default: the
        recorder's monotonic wall clock)."""

        def body() -> None:
            if not self._begin(t_s, wall_time_s):
                return
            for path, value in scalars.items():
                self._scalar(path, _row(value))
            for path, bits in (alarms or {}).items():
                self._scalar(path, float(int(bits)))
                self._alarm_event(path, int(bits))
            for path, state in (states or {}).items():
                self._state(path, state)
            self._end_step()

        self._guarded(body)

    def log_record(
        self,
        record: Any,
        extra: Mapping[str, _Value] | None = None,
        *,
        wall_time_s: float | None = None,
    ) -> None:
        """Log one tick's record at ``record.t_s`` as its type describes it: every
        ``(field, unit, entity path, how)`` of ``record.ENTITIES`` (how: "scalar", "state" or
        "alarms", as :meth:`log_values` takes them; uL, uL/h and s are logged in mL, mL/h and
        ms), then the ``extra`` values by entity path (they replace the record's)."""
        logged: dict[str, dict[str, Any]] = {"scalar": {}, "state": {}, "alarms": {}}
        for name, unit, path, how in record.ENTITIES:
            value, convert = getattr(record, name), _TO_ENTITY_UNIT.get(unit)
            logged[how][path] = value if value is None or convert is None else convert(value)
        scalars, states, alarms = logged.values()
        scalars.update(extra or {})
        self.log_values(record.t_s, scalars, states=states, alarms=alarms, wall_time_s=wall_time_s)

    def log_emulator_record(
        self,
        record: Any,
        *,
        theta_true: tuple[float, float, float],
        wall_time_s: float | None = None,
    ) -> None:
        """:meth:`log_record` of a ``patient_emulator.emulator_core.EmulatorRecord`` and the
        patient's (C50p ug/mL, C50r ng/mL, gamma)."""
        theta = dict(zip(_THETA_TRUE, theta_true, strict=True))
        self.log_record(record, theta, wall_time_s=wall_time_s)

    def log_controller_tick(
        self,
        step: Any,
        events: Iterable[Any] = (),
        *,
        diagnostics: Any = None,
        step_time_s: float | None = None,
        wall_time_s: float | None = None,
    ) -> None:
        """:meth:`log_record` of a ``controllers.supervisor.ControllerStep`` (its held values on
        every tick), the BIS guide lines (:data:`BIS_GUIDE_LINES`) and, on the ticks where the
        controller ran, the step time (``step_time_s`` if given) and the criterion and predicted
        BIS of its ``diagnostics`` (not in the step); its ``SupervisorEvent`` s as TextLog
        (warnings for holds, clamps, alarms, EMCY, unacknowledged commands and fallbacks)."""
        ran = bool(step.controller_ran)
        d = diagnostics if ran else None
        extra: dict[str, _Value] = {
            Paths.BIS_TARGET_BAND: BIS_GUIDE_LINES,
            Paths.CRITERION: None if d is None else d.criterion,
            Paths.PREDICTED_BIS: None if d is None else d.predicted_bis,
        }
        if step_time_s is not None or not ran:  # the step's held solve time is not logged
            extra[Paths.STEP_TIME_MS] = None if step_time_s is None else float(step_time_s) * 1e3
        self.log_record(step, extra, wall_time_s=wall_time_s)
        for e in events:
            kind = getattr(e.kind, "value", str(e.kind))
            warn = kind in _WARN_EVENTS or (
                kind == "controller" and e.message.startswith(("fallback", "invalid"))
            )
            self.log_event(
                e.t_s,
                f"{kind} 0x{e.node_id:02X}: {e.message}",
                level="WARN" if warn else "INFO",
                wall_time_s=wall_time_s,
            )

    def log_emulator_step(
        self,
        t_s: float,
        *,
        bis_true: float,
        ce_propofol_ug_ml: float,
        cp_propofol_ug_ml: float,
        ce_remifentanil_ng_ml: float,
        cp_remifentanil_ng_ml: float,
        theta_true: tuple[float, float, float],
        delivered_propofol_mg_s: float,
        delivered_remifentanil_ug_s: float,
        delivered_propofol_ml_h: float,
        delivered_remifentanil_ml_h: float,
        propofol_state: object,
        remifentanil_state: object,
        propofol_alarms: int,
        remifentanil_alarms: int,
        monitor_bis: float | None,
        sqi_pct: float | None,
        bis_valid: bool,
        propofol_volume_infused_ml: float | None = None,
        remifentanil_volume_infused_ml: float | None = None,
        wall_time_s: float | None = None,
    ) -> None:
        """Log one emulator tick by keyword, in the entities' units, states and alarms as
        :meth:`log_values` does: the patient's BIS (before the noise and the monitor) and theta,
        what was delivered over the last tick, the monitor's BIS (``None`` when it marks it
        invalid); the volumes infused since the last reset are optional."""
        p, r = pump_paths("propofol"), pump_paths("remifentanil")
        scalars: dict[str, _Value] = {
            Paths.BIS_TRUE: bis_true,
            Paths.CE_PROPOFOL_UG_ML: ce_propofol_ug_ml,
            Paths.CP_PROPOFOL_UG_ML: cp_propofol_ug_ml,
            Paths.CE_REMIFENTANIL_NG_ML: ce_remifentanil_ng_ml,
            Paths.CP_REMIFENTANIL_NG_ML: cp_remifentanil_ng_ml,
            **dict(zip(_THETA_TRUE, theta_true, strict=True)),
            Paths.DELIVERED_PROPOFOL_MG_S: delivered_propofol_mg_s,
            Paths.DELIVERED_REMIFENTANIL_UG_S: delivered_remifentanil_ug_s,
            Paths.MONITOR_BIS: monitor_bis,
            Paths.MONITOR_SQI_PCT: sqi_pct,
            Paths.MONITOR_BIS_VALID: bis_valid,
            p.delivered_ml_h: delivered_propofol_ml_h,
            r.delivered_ml_h: delivered_remifentanil_ml_h,
            p.volume_infused_ml: propofol_volume_infused_ml,
            r.volume_infused_ml: remifentanil_volume_infused_ml,
        }
        self.log_values(
            t_s,
            scalars,
            states={p.state: propofol_state, r.state: remifentanil_state},
            alarms={p.alarms: propofol_alarms, r.alarms: remifentanil_alarms},
            wall_time_s=wall_time_s,
        )

    def log_controller_step(
        self,
        t_s: float,
        *,
        bis_measured: float | None,
        propofol_mg_s: float,
        remifentanil_ug_s: float,
        propofol_ml_h: float | None = None,
        remifentanil_ml_h: float | None = None,
        bis_filtered: float | None = None,
        y_ref: float | None = None,
        model_index: int | None = None,
        theta: tuple[float, float, float] | None = None,
        criterion: Sequence[float] | None = None,
        predicted_bis: Sequence[float] | None = None,
        solver_status: str | None = None,
        step_time_s: float | None = None,
        wall_time_s: float | None = None,
    ) -> None:
        """Log one controller tick by keyword (``None``: not measured, or not this controller's),
        in the entities' units but ``step_time_s`` (s, logged in ms): ``y_ref`` is the BIS
        reference the optimiser tracked, ``criterion`` that of every model (MMPC: 45 values),
        ``predicted_bis`` the BIS over the horizon (one step apart); the BIS guide lines always."""
        scalars: dict[str, _Value] = {
            Paths.BIS_MEASURED: bis_measured,
            Paths.BIS_FILTERED: bis_filtered,
            Paths.BIS_REFERENCE: y_ref,
            Paths.BIS_TARGET_BAND: BIS_GUIDE_LINES,
            Paths.COMMANDED_PROPOFOL_MG_S: propofol_mg_s,
            Paths.COMMANDED_REMIFENTANIL_UG_S: remifentanil_ug_s,
            pump_paths("propofol").commanded_ml_h: propofol_ml_h,
            pump_paths("remifentanil").commanded_ml_h: remifentanil_ml_h,
            Paths.MODEL_INDEX: model_index,
            Paths.THETA_C50P_ESTIMATE: None if theta is None else theta[0],
            Paths.THETA_C50R_ESTIMATE: None if theta is None else theta[1],
            Paths.THETA_GAMMA_ESTIMATE: None if theta is None else theta[2],
            Paths.CRITERION: criterion,
            Paths.PREDICTED_BIS: predicted_bis,
            Paths.STEP_TIME_MS: None if step_time_s is None else float(step_time_s) * 1e3,
        }
        self.log_values(
            t_s, scalars, states={Paths.SOLVER_STATUS: solver_status}, wall_time_s=wall_time_s
        )

    def log_controller_output(
        self,
        t_s: float,
        diagnostics: Any,
        *,
        propofol_mg_s: float,
        remifentanil_ug_s: float,
        propofol_ml_h: float | None = None,
        remifentanil_ml_h: float | None = None,
        step_time_s: float | None = None,
        wall_time_s: float | None = None,
    ) -> None:
        """:meth:`log_controller_step` from a ``controllers.base.Diagnostics`` (``None`` on a
        tick where the controller did not run: rates only), plus its events as TextLog
        (fallbacks as warnings). ``step_time_s`` defaults to the solver's ``solve_time_s``."""
        d = diagnostics
        self.log_controller_step(
            t_s,
            bis_measured=None if d is None else d.bis_measured,
            propofol_mg_s=propofol_mg_s,
            remifentanil_ug_s=remifentanil_ug_s,
            propofol_ml_h=propofol_ml_h,
            remifentanil_ml_h=remifentanil_ml_h,
            bis_filtered=None if d is None else d.bis_filtered,
            y_ref=None if d is None else d.y_ref,
            model_index=None if d is None else d.model_index,
            theta=None if d is None else d.theta,
            criterion=None if d is None else d.criterion,
            predicted_bis=None if d is None else d.predicted_bis,
            solver_status=None if d is None else d.solver_status,
            step_time_s=step_time_s if step_time_s is not None or d is None else d.solve_time_s,
            wall_time_s=wall_time_s,
        )
        for event in () if d is None else d.events:
            kind = getattr(event.kind, "value", str(event.kind))
            level = "WARN" if kind in ("fallback", "invalid-measurement") else "INFO"
            self.log_event(
                event.t_s, f"{kind}: {event.message}", level=level, wall_time_s=wall_time_s
            )

    def log_event(
        self,
        t_s: float,
        text: str,
        *,
        level: str = "INFO",
        source: str | None = None,
        wall_time_s: float | None = None,
    ) -> None:
        """Log a text event (alarm, fallback, model switch, bad frame) at simulation time ``t_s``
        (s) on ``events/<source>`` (default: the recorder's side); ``level``: TRACE, DEBUG, INFO,
        WARN, ERROR or CRITICAL; ``wall_time_s`` as :meth:`log_values` takes it."""
        if level not in _TEXT_LEVELS:
            raise ValueError(f"level: {level!r} is not one of {list(_TEXT_LEVELS)}")

        def body() -> None:
            if not self._begin(t_s, wall_time_s):
                return
            self._set_time()
            self._stream.log(Paths.events(source or self.side), rr.TextLog(text, level=level))

        self._guarded(body)
