"""``tiva-controller``: the controller process of a TIVA-CAN session (node 0x01).

It opens the bus (python-can configuration, :mod:`bridge.bus`), builds the controller, prints
``READY`` on stdout, then follows the emulator's simulation clock
(the session contract, :mod:`protocols.session`):

* until the first SIM_CLOCK it sends its heartbeat every wall second (the emulator starts tick 0
  once it has seen it); SIM_CLOCK(t) and the monitor's heartbeat (the tick's last frame in
  lockstep) complete tick t together, in either order (through ``tiva-bridge`` gateways in real
  time they come from different senders and may arrive swapped), each tick once; receiving
  runs in this thread (:meth:`bridge.controller_link.ControllerLink.get`), but during the SDO reads;
* at the first tick it boots the devices: NMT pre-operational to 0x21, 0x22, 0x30; SDO reads of
  the drug code (0x2000), concentration (0x2001) and maximum rate (0x2003) of both pumps; on a
  drug or concentration that differs from what it was told it logs every mismatch (node, object,
  expected, read), sends NMT stop to all nodes and exits with REFUSED; otherwise NMT start;
* every tick: :meth:`controllers.supervisor.ControllerCore.on_tick` (the controller runs at its
  sampling instants; stale/invalid BIS hold with EMCY 0xFF10; pump alarms reported), then the
  PUMP_CMD frames, its EMCY frames, its heartbeat and, in lockstep, SIM_ACK(t);
* ``--solver sqp|ipopt`` picks the NMPC/MMPC solver (sqp, the compiled default, or the
  paper's IPOPT);
* it watches the heartbeat of every device on the monotonic wall clock: a device silent for
  ``--heartbeat-timeout-s`` (in lockstep counted from the later of its heartbeat and the last
  SIM_ACK) ends the process with :attr:`~protocols.session.ControllerExit.PEER_LOST`.

Exit codes: :class:`protocols.session.ControllerExit` (ERROR also when no SIM_CLOCK comes within
``--start-timeout-s``). On every exit path the
per-step record (``controller_steps.csv``), the events (``controller_events.csv``) and a summary
(``controller.json``: exit code and reason, SDO values, frame counts) are flushed to ``--out``.
The same steps and events go to the session's rerun recording (:mod:`bridge.recording`:
``controller.rrd`` in ``--recording-dir``, default ``--out``; ``--connect`` streams live to a
viewer, ``--no-rrd`` writes no file). On an interrupt the devices are left to their own deadman
(PROTOCOL.md 4.3).
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any, Final

import can

from bridge.controller_link import HEARTBEAT_TIMEOUT_S, ControllerLink, SdoReadError
from bridge.processes import args as cli_args
from bridge.processes.args import add_process_bus_arguments, open_process_bus
from bridge.recording import RecordingOptions, SessionRecorder, add_recording_arguments
from bridge.secure_bus import security_report
from controllers.base import Controller
from controllers.devices import DeviceClients
from controllers.presets import CONTROLLER_PRESETS
from controllers.registry import CONTROLLER_NAMES, make_controller
from controllers.supervisor import (
    ControllerCore,
    PumpSetup,
    StepRecorder,
    SupervisorEvent,
    SupervisorEventKind,
)
from patient_emulator.models.population import DEFAULT_PRESET, PRESETS, draw_patient
from patient_emulator.models.spec import DEFAULT_COVARIATES, nominal_spec
from protocols.descriptions import (
    OD_CMD_TIMEOUT,
    OD_CONCENTRATION_UG_ML,
    OD_DRUG_CODE,
    OD_FALLBACK,
    OD_MAX_RATE,
    PUMP_DRUGS,
    DrugCode,
)
from protocols.errors import TivaHilError
from protocols.frames import ClockMode, ClockState, NmtCommand, SimClock
from protocols.ids import (
    DEVICE_NODE_IDS,
    NODE_CONTROLLER,
    NODE_PROPOFOL_PUMP,
    NODE_REMIFENTANIL_PUMP,
)
from protocols.session import CONTROLLER_EVENTS_FILE as EVENTS_FILE
from protocols.session import CONTROLLER_STEPS_FILE as STEPS_FILE
from protocols.session import CONTROLLER_SUMMARY_FILE as SUMMARY_FILE
from protocols.session import (
    READY,
    ControllerExit,
    TickCompletion,
)

logger = logging.getLogger("tiva-controller")

#: the safety objects the safety monitor re-reads, by PumpSetup name
SAFETY_OD: Final = {
    "drug_code": OD_DRUG_CODE,
    "concentration_ug_ml": OD_CONCENTRATION_UG_ML,
    "max_rate_ul_h": OD_MAX_RATE,
    "cmd_timeout_ms": OD_CMD_TIMEOUT,
    "fallback": OD_FALLBACK,
}


#: how long the controller waits for the first SIM_CLOCK, s (monotonic)
START_TIMEOUT_S: Final = 30.0
_POLL_S: Final = 0.05
#: the controller's heartbeat period when no tick sends it (before the first SIM_CLOCK, and
#: while a lockstep tick waits for a frame that was lost), s of wall time
_ANNOUNCE_PERIOD_S: Final = 1.0


class BootRefusedError(TivaHilError, RuntimeError):
    """The devices are not what the controller was told (every mismatch in the message)."""


@dataclass
class Outcome:
    """How the run ended."""

    exit_code: int
    reason: str
    details: dict[str, Any] = field(default_factory=dict)


class _Signals:
    """SIGINT and SIGTERM set a flag the loop checks (nothing is done in the handler)."""

    def __init__(self) -> None:
        self.received: int | None = None

    def install(self) -> None:
        signal.signal(signal.SIGINT, self._on)
        signal.signal(signal.SIGTERM, self._on)

    def _on(self, signum: int, frame: FrameType | None) -> None:
        if self.received is None:
            self.received = signum


class ControllerProcess:
    """The loop of ``tiva-controller`` (see the module docstring).

    Parameters
    ----------
    link
        The controller's attachment to the bus.
    controller
        A fresh controller.
    concentrations_ug_ml
        Per pump node id, the concentration the controller was told, ug/mL.
    recorder
        Where steps and events go (CSV).
    start_timeout_s
        How long to wait for the first SIM_CLOCK, s.
    rerun
        The controller's part of the session's rerun recording, if any.
    """

    def __init__(
        self,
        link: ControllerLink,
        controller: Controller,
        concentrations_ug_ml: dict[int, int],
        recorder: StepRecorder,
        start_timeout_s: float = START_TIMEOUT_S,
        rerun: SessionRecorder | None = None,
    ) -> None:
        self.link = link
        self.controller = controller
        self.concentrations_ug_ml = concentrations_ug_ml
        self.recorder = recorder
        self.rerun = rerun
        self.start_timeout_s = start_timeout_s
        self.clients = DeviceClients()
        self.core: ControllerCore | None = None
        self.setups: dict[int, PumpSetup] = {}
        self.ticks = 0
        self.last_t_s: float | None = None
        self.safety_events: list[SupervisorEvent] = []
        self.mode: ClockMode | None = None

    def boot(self, t_s: float) -> ControllerCore:
        """NMT pre-operational, SDO checks, NMT start; the core for the checked pumps.

        Raises
        ------
        BootRefusedError
            A drug code or concentration differs (after NMT stop to all nodes).
        SdoReadError
            A device did not answer an SDO read.
        """
        self.link.nmt(NmtCommand.ENTER_PRE_OPERATIONAL)
        mismatches: list[str] = []
        with self.link.receiving():  # one receive thread feeds the SDO reads
            for node in (NODE_PROPOFOL_PUMP, NODE_REMIFENTANIL_PUMP):
                drug, _ = PUMP_DRUGS[node]
                expected_conc = self.concentrations_ug_ml[node]
                read_drug = self.link.sdo_read(node, *OD_DRUG_CODE)
                read_conc = self.link.sdo_read(node, *OD_CONCENTRATION_UG_ML)
                read_max = self.link.sdo_read(node, *OD_MAX_RATE)
                if read_drug != drug:
                    mismatches.append(
                        f"node 0x{node:02X}, object 0x{OD_DRUG_CODE.index:04X} (drug code): "
                        f"expected {int(drug)} ({drug.name}), read {read_drug}"
                    )
                if read_conc != expected_conc:
                    mismatches.append(
                        f"node 0x{node:02X}, object 0x{OD_CONCENTRATION_UG_ML.index:04X} "
                        f"(concentration in ug/mL): expected {expected_conc}, read {read_conc}"
                    )
                if not mismatches:
                    self.setups[node] = PumpSetup(
                        node,
                        DrugCode(read_drug),
                        read_conc,
                        read_max,
                        self.link.sdo_read(node, *OD_CMD_TIMEOUT),
                        self.link.sdo_read(node, *OD_FALLBACK),
                    )
        if mismatches:
            self.link.nmt(NmtCommand.STOP, (0,))
            raise BootRefusedError("; ".join(mismatches))
        self.link.nmt(NmtCommand.START)
        events = [
            SupervisorEvent(
                t_s,
                SupervisorEventKind.BOOT,
                node,
                f"SDO: drug {s.drug_code.name}, {s.concentration_ug_ml} ug/mL, "
                f"maximum {s.max_rate_ul_h} uL/h; NMT start",
            )
            for node, s in self.setups.items()
        ]
        self.recorder.write(None, events)
        if self.rerun is not None:
            for e in events:
                self.rerun.log_event(t_s, f"{e.kind.value} 0x{e.node_id:02X}: {e.message}")
        return ControllerCore(
            self.controller, self.setups[NODE_PROPOFOL_PUMP], self.setups[NODE_REMIFENTANIL_PUMP]
        )

    def tick(self, clock: SimClock) -> None:
        """Tick ``clock.t_s`` is complete: step, record, send, acknowledge."""
        t_s = clock.t_s
        if self.core is None:
            self.core = self.boot(t_s)
        out = self.core.on_tick(self.clients.tick_inputs(t_s))
        lockstep = clock.mode is ClockMode.LOCKSTEP
        # the tick's row is on disk before its frames leave: a tick the emulator saw
        # acknowledged is a tick recorded, whenever this process is killed
        self.recorder.write(out.step, out.events)
        self.ticks += 1
        self.last_t_s = t_s
        with self.link.endpoint.sending_together():  # one write to a hub for the tick's frames
            for command, node in out.nmt:  # the safety stop, before any PUMP_CMD
                self.link.nmt(command, (node,))
            self.link.send(out.commands)
            self.link.send(out.emcy)
            self.link.heartbeat()
            if lockstep and not out.rereads:
                self.link.sim_ack(clock.t_ms)
        events = list(out.events)
        reread_events: list[SupervisorEvent] = []
        if out.rereads:  # the safety monitor's re-reads, while the emulator serves SDO
            with self.link.receiving():
                for node in out.rereads:
                    try:
                        values = {n: self.link.sdo_read(node, *od) for n, od in SAFETY_OD.items()}
                    except SdoReadError as exc:  # e.g. a repeated SDO frame: tried next tick
                        logger.warning("t = %g s: safety re-read failed: %s", t_s, exc)
                        reread_events.append(
                            SupervisorEvent(t_s, SupervisorEventKind.REREAD_FAILED, node, str(exc))
                        )
                        continue
                    self.core.config_read(t_s, node, values)
            if reread_events:
                self.recorder.write(None, reread_events)
                events += reread_events
            if lockstep:
                self.link.sim_ack(clock.t_ms)
        self.safety_events += [e for e in events if e.kind.value.startswith("safety-")]
        if self.rerun is not None:
            self.rerun.log_controller_tick(out.step, events, diagnostics=out.diagnostics)

    def run(self, signals: _Signals) -> Outcome:
        """Follow the clock until finished, a signal, a lost device or a failure."""
        started = time.monotonic()
        ticks = TickCompletion()
        released: float | None = None  # monotonic time of the last completed tick
        announced: float | None = None  # monotonic time of the latest heartbeat sent
        while True:
            if signals.received is not None:
                name = signal.Signals(signals.received).name
                code = (
                    ControllerExit.INTERRUPTED
                    if signals.received == signal.SIGINT
                    else ControllerExit.TERMINATED
                )
                return Outcome(code, f"{name} received")
            try:
                received = self.link.get(_POLL_S)
            except can.CanError as exc:
                return Outcome(ControllerExit.ERROR, f"bus failure: {exc}")
            if received is not None:
                frame = received.frame
                if isinstance(frame, SimClock):
                    if frame.state is ClockState.FINISHED:
                        return Outcome(
                            ControllerExit.OK, f"SIM_CLOCK finished at t = {frame.t_s:g} s"
                        )
                    self.mode = frame.mode
                else:
                    self.clients.update(frame, 0.0 if ticks.clock is None else ticks.clock.t_s)
                complete = ticks.on_frame(frame)
                if complete is not None:
                    self.tick(complete)  # sends the controller's heartbeat too
                    released = announced = time.monotonic()
            clock = ticks.clock
            now = time.monotonic()
            if announced is None or now - announced >= _ANNOUNCE_PERIOD_S:
                # before the first SIM_CLOCK: the emulator starts tick 0 once it has seen it;
                # while a lockstep tick waits for a lost frame: the controller is alive
                self.link.heartbeat()
                announced = now
            lockstep = clock is not None and clock.mode is ClockMode.LOCKSTEP
            lost = self.link.lost_devices(now, released if lockstep else None)
            if lost:
                names = ", ".join(f"0x{n:02X}" for n in lost)
                return Outcome(
                    ControllerExit.PEER_LOST,
                    f"heartbeat lost: {names} silent for {self.link.heartbeat_timeout_s:g} s",
                    {"lost_nodes": [f"0x{n:02X}" for n in lost]},
                )
            if clock is None and now - started > self.start_timeout_s:
                return Outcome(
                    ControllerExit.ERROR, f"no SIM_CLOCK received within {self.start_timeout_s:g} s"
                )


# ------------------------------------------------------------------------------- command line


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="tiva-controller",
        description="The controller process (node 0x01) of a TIVA-CAN session.",
        epilog="Exit codes: 2 bad arguments, "
        + ", ".join(f"{c.value} {c.name.lower().replace('_', ' ')}" for c in ControllerExit)
        + ".",
    )
    parser.add_argument(
        "--controller",
        type=cli_args.controller_name,
        default="pid",
        metavar="NAME",
        help=f"one of {', '.join(CONTROLLER_NAMES)}, or your own as module:factory (a callable "
        "taking the patient spec and returning a controllers.base.Controller; the module must be "
        "importable, e.g. on PYTHONPATH) (default %(default)s)",
    )
    parser.add_argument(
        "--preset",
        choices=sorted(CONTROLLER_PRESETS),
        default="corrected",
        help="controller preset (default %(default)s)",
    )
    parser.add_argument(
        "--solver",
        choices=("sqp", "ipopt"),
        default="sqp",
        help="NLP solver of the NMPC and MMPC: sqp (a Gauss-Newton SQP compiled with the "
        "CasADi-generated problem; default) or ipopt (the reference, about 20x slower)",
    )
    who = parser.add_mutually_exclusive_group()
    who.add_argument(
        "--patient",
        type=cli_args.patient,
        default=None,
        metavar="AGE,HEIGHT,WEIGHT,SEX",
        help="the patient's covariates for the internal model (default 35,170,70,M)",
    )
    who.add_argument("--seed", type=cli_args.integer("seed"), default=None, help="population seed")
    parser.add_argument(
        "--index", type=cli_args.integer("index"), default=None, help="patient index, with --seed"
    )
    parser.add_argument(
        "--population-preset",
        type=cli_args.population_preset("tiva-controller", "--population-preset"),
        choices=PRESETS,
        default=DEFAULT_PRESET,
        metavar="NAME",
        help=f"population preset of --seed/--index, one of {', '.join(PRESETS)}: the internal "
        "model is that patient's nominal one (PatientDraw.nominal: the covariate model of the "
        "preset's PK models, without the draw; the legacy presets' has the transposed coupling "
        "of --preset legacy) (default %(default)s)",
    )
    parser.add_argument(
        "--propofol-ug-ml",
        type=cli_args.integer("propofol_ug_ml", minimum=1),
        default=PUMP_DRUGS[NODE_PROPOFOL_PUMP][1],
        help="propofol concentration the pump must hold, ug/mL (%(default)s)",
    )
    parser.add_argument(
        "--remifentanil-ug-ml",
        type=cli_args.integer("remifentanil_ug_ml", minimum=1),
        default=PUMP_DRUGS[NODE_REMIFENTANIL_PUMP][1],
        help="remifentanil concentration the pump must hold, ug/mL (%(default)s)",
    )
    parser.add_argument(
        "--heartbeat-timeout-s",
        type=cli_args.positive_float("heartbeat_timeout_s", " s"),
        default=HEARTBEAT_TIMEOUT_S,
        help="a device silent this long (wall clock) is lost, s (%(default)s)",
    )
    parser.add_argument(
        "--start-timeout-s",
        type=cli_args.positive_float("start_timeout_s", " s"),
        default=START_TIMEOUT_S,
        help="wait this long for the first SIM_CLOCK, s (%(default)s)",
    )
    parser.add_argument(
        "--out", type=Path, default=Path("."), metavar="DIR", help="output folder (.)"
    )
    parser.add_argument(
        "--recording-dir",
        type=Path,
        default=None,
        metavar="DIR",
        help="the session folder: names the rerun recording and receives controller.rrd "
        "(default: --out)",
    )
    parser.add_argument("--log-level", default="INFO", help="logging level (%(default)s)")
    add_recording_arguments(parser)
    add_process_bus_arguments(parser)
    return parser


def _patient_spec(args: argparse.Namespace) -> Any:
    """The internal model's spec: the nominal model of patient ``--index`` of ``--seed`` in
    ``--population-preset`` (as the study builds its controllers), else the covariate model of
    ``--patient`` (default 35,170,70,M) with the default PK models."""
    if args.seed is not None:
        return draw_patient(args.seed, args.index, args.population_preset).nominal
    return nominal_spec(args.patient or DEFAULT_COVARIATES)


def _write_summary(path: Path, outcome: Outcome, args: argparse.Namespace, proc: Any) -> None:
    summary: dict[str, Any] = {
        "exit_code": outcome.exit_code,
        "reason": outcome.reason,
        **outcome.details,
        "controller": args.controller,
        "preset": args.preset,
        "population_preset": args.population_preset if args.seed is not None else None,
        "solver": args.solver if args.controller in ("nmpc", "mmpc", "mmpc-calm") else None,
        "node_id": f"0x{NODE_CONTROLLER:02X}",
    }
    if proc is not None:
        counts = proc.link.endpoint.counts
        summary.update(
            ticks=proc.ticks,
            last_t_s=proc.last_t_s,
            clock_mode=None if proc.mode is None else proc.mode.name,
            pumps={
                f"0x{n:02X}": {
                    "drug": s.drug_code.name,
                    "concentration_ug_ml": s.concentration_ug_ml,
                    "max_rate_ul_h": s.max_rate_ul_h,
                }
                for n, s in proc.setups.items()
            },
            frames={
                "received": counts.received,
                "delivered": counts.delivered,
                "ignored": counts.ignored,
                "repeated": counts.repeated,
                "lost": counts.lost,
                "bad": {k.name: n for k, n in counts.bad},
            },
            device_emcy=[
                {"t_s": t, "node_id": f"0x{e.node_id:02X}", "error_code": f"0x{e.error_code:04X}"}
                for t, e in proc.clients.emcy_log
            ],
            faults_injected=dict(getattr(proc.link.bus, "injected", {})),
            security=security_report(proc.link.bus),
            safety_events=[
                {
                    "t_s": e.t_s,
                    "kind": e.kind.value,
                    "node_id": f"0x{e.node_id:02X}",
                    "message": e.message,
                }
                for e in proc.safety_events
            ],
            last_heartbeat_state={
                f"0x{n:02X}": None if s is None else s.name
                for n in DEVICE_NODE_IDS
                for s in [proc.link.heartbeat_state(n)]
            },
        )
    path.write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if (args.seed is None) != (args.index is None):
        parser.error("--seed and --index: give both (the patient of a population) or neither")
    logging.basicConfig(
        level=args.log_level.upper(), format="%(asctime)s tiva-controller %(message)s"
    )
    signals = _Signals()
    signals.install()
    try:
        args.out.mkdir(parents=True, exist_ok=True)
        recorder = StepRecorder(args.out / STEPS_FILE, args.out / EVENTS_FILE)
    except OSError as exc:
        print(f"tiva-controller: error: --out: cannot write {args.out}: {exc}", file=sys.stderr)
        return ControllerExit.ERROR
    proc: ControllerProcess | None = None
    link: ControllerLink | None = None
    rerun: SessionRecorder | None = None
    outcome = Outcome(ControllerExit.ERROR, "not started")
    try:
        rerun = SessionRecorder(
            args.recording_dir or args.out, "controller", RecordingOptions.from_args(args)
        )
        if args.seed is not None:  # the study's way: the draw's nominal model, as it is
            controller = make_controller(
                args.controller,
                None,
                args.preset,
                nominal=_patient_spec(args),
                solver_method=args.solver,
            )
        else:
            controller = make_controller(
                args.controller, _patient_spec(args), args.preset, solver_method=args.solver
            )
        link = ControllerLink(
            open_process_bus(args, "tiva-controller"),
            heartbeat_timeout_s=args.heartbeat_timeout_s,
        )
        proc = ControllerProcess(
            link,
            controller,
            {
                NODE_PROPOFOL_PUMP: args.propofol_ug_ml,
                NODE_REMIFENTANIL_PUMP: args.remifentanil_ug_ml,
            },
            recorder,
            args.start_timeout_s,
            rerun,
        )
        print(READY, flush=True)
        outcome = proc.run(signals)
    except BootRefusedError as exc:
        outcome = Outcome(ControllerExit.REFUSED, f"refused to start: {exc}")
    except SdoReadError as exc:
        outcome = Outcome(ControllerExit.ERROR, f"boot failed: {exc}")
    except (can.CanError, ValueError, OSError) as exc:
        outcome = Outcome(ControllerExit.ERROR, f"{type(exc).__name__}: {exc}")
    except KeyboardInterrupt:  # a SIGINT before the handler was installed
        outcome = Outcome(ControllerExit.INTERRUPTED, "SIGINT received")
    finally:
        recorder.close()
        if rerun is not None:
            rerun.close()
        if link is not None:
            link.close()
        try:
            _write_summary(args.out / SUMMARY_FILE, outcome, args, proc)
        except OSError as exc:
            logger.error("cannot write %s: %s", args.out / SUMMARY_FILE, exc)
    stream = sys.stderr if outcome.exit_code else sys.stdout
    print(f"tiva-controller: {outcome.reason} (exit {outcome.exit_code})", file=stream)
    return outcome.exit_code


if __name__ == "__main__":
    raise SystemExit(main())
