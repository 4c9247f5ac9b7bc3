"""System tests on a real SocketCAN ``vcan0``, inside the QEMU micro-VM of ``vcan_vm.py``.

The VM boots once per test run (``vm_run`` in ``conftest.py``, shared by pytest-xdist workers)
and runs :func:`vm_commands`, three guest processes of this module (the project's sources are
compiled on the host first: the guest would compile them in every process):

``checks``
    every check of :data:`GUEST_CHECKS` (AF_CAN on vcan0, the default bus, candump capture,
    codec frames across two processes, cansend bad frames into a node endpoint), printed as
    JSON;
``sessions``
    the two-process lockstep sessions of :data:`SESSIONS` (``tiva-controller`` and
    ``tiva-emulator`` on ``--interface socketcan --channel vcan0``, captured by ``candump -L``;
    the PID one with cansend injections), left in the writable folder ``$TIVA_HIL_VM_OUT``;
``reference``
    the in-process loop of each session on the same (guest) CPU, in the background from the
    start (beside the checks, on the guest's second vCPU), left in the same folder; the
    patient's covariates come from the host (``patient_emulator.models.spec.DEFAULT_COVARIATES``, as
    the
    two processes use): importing that module pulls in rerun, some 17 s of the emulated CPU.

The tests judge those results on the host, against the frames this module built and against
third-party peers (python-can's candump log reader, cantools with our DBC, an E2E receiver of
our own following the capture).

Hook for more system tests: add a guest check (a function returning JSON-able data) to
:data:`GUEST_CHECKS`, a session to :data:`SESSIONS`, or a command to :func:`vm_commands`
(:func:`guest_commands` takes the argument lists of this module's roles), and a test that reads
its result. Everything still runs in one boot.
"""

from __future__ import annotations

import csv
import json
import queue
import shutil
import subprocess
import sys
import threading
import time
import traceback
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any, Final

import pytest

from protocols.e2e_p11 import E2ECounter, E2EReceiver, RxStatus
from protocols.frames import (
    NO_VALUE,
    BisFlags,
    BisProc1,
    BisProc3,
    Frame,
    PumpAlarm,
    PumpCmd,
    PumpState,
    PumpStatus,
    PumpVolume,
    decode,
)
from protocols.ids import (
    COB_BIS_PROC1,
    COB_BIS_PROC2,
    NODE_PROPOFOL_PUMP,
    NODE_REMIFENTANIL_PUMP,
)
from tests.system.vcan_vm import VCAN, VmCommand, VmResult, VmSession, compile_sources

pytestmark = pytest.mark.system

REPO: Final = Path(__file__).resolve().parents[2]
GUEST_MODULE: Final = "tests.system.test_vcan_vm"
#: candump sync markers: IDs no TIVA-CAN or CANopen frame uses
MARK_START: Final = 0x7FF
MARK_END: Final = 0x7FE
#: a guard so a broken guest check ends instead of hanging (not an assertion), s
GUARD_S: Final = 300.0


def codec_frames() -> list[Frame]:
    """The process frames the transport checks send, each stamped by its stream's counter."""
    counters: dict[int, E2ECounter] = {}

    def stamp(frame: Frame) -> Frame:
        return counters.setdefault(frame.cob_id, E2ECounter()).stamp(frame)

    unstamped: list[Frame] = [
        PumpStatus(NODE_PROPOFOL_PUMP, PumpState.INFUSING, PumpAlarm(0), 12_500, 7),
        BisProc1(452, 987, 0),
        PumpCmd.set_rate(NODE_PROPOFOL_PUMP, 8, 13_000),
        PumpStatus(NODE_PROPOFOL_PUMP, PumpState.INFUSING, PumpAlarm(0), 13_000, 8),
        BisProc1(463, 975, 12),
        PumpVolume(NODE_REMIFENTANIL_PUMP, 1_234, 487),
        BisProc3(BisFlags(0), 0, 4_321),
        BisProc1(0xFFFF, 0xFFFF, 0xFFFF),
    ]
    return [stamp(f) for f in unstamped]


def _bis_frame(counter: int, bis_x10: int) -> BisProc1:
    return BisProc1(bis_x10, 950, 0, counter=counter)


def _bis_x10(frame: Frame) -> int:
    assert isinstance(frame, BisProc1), frame
    return frame.bis_x10


def _bad_crc(data: bytes) -> bytes:
    return bytes([data[0] ^ 0x5A]) + data[1:]


#: the injection sequence of the bad-frame check: (frame data, what the endpoint must do)
INJECTIONS: Final = (
    (_bis_frame(1, 450).encode(), "delivered"),
    (_bad_crc(_bis_frame(2, 460).encode()), "CRC"),
    (_bis_frame(2, 460).encode(), "delivered"),
    (_bis_frame(9, 470).encode(), "SEQUENCE"),  # delta 7 from 2: a jump
    (_bis_frame(10, 480).encode(), "SYNCING"),  # first valid frame after the jump
    (_bis_frame(11, 490).encode(), "delivered"),  # second: re-synchronised
)


# ---------------------------------------------------------------------------------------------
# guest side (runs inside the VM)


def _message_json(msg: Any) -> dict[str, Any]:
    return {
        "id": msg.arbitration_id,
        "data": bytes(msg.data).hex(),
        "extended": msg.is_extended_id,
        "remote": msg.is_remote_frame,
        "error": msg.is_error_frame,
    }


def _open_vcan() -> Any:
    import can

    return can.Bus(interface="socketcan", channel=VCAN)


def _send(bus: Any, cob_id: int, data: bytes) -> None:
    import can

    bus.send(can.Message(arbitration_id=cob_id, data=data, is_extended_id=False))


def _lines(stream: Any) -> queue.Queue[str | None]:
    """The lines of ``stream`` as they come, then None at its end."""
    lines: queue.Queue[str | None] = queue.Queue()

    def pump() -> None:
        for line in stream:
            lines.put(line)
        lines.put(None)

    threading.Thread(target=pump, daemon=True).start()
    return lines


def _wait_line(lines: queue.Queue[str | None], what: str, deadline_s: float) -> str:
    while time.monotonic() < deadline_s:
        try:
            line = lines.get(timeout=0.5)
        except queue.Empty:
            continue
        if line is None:
            raise EOFError(f"the output ended before a line with {what!r} (see stderr)")
        if what in line:
            return line
    raise TimeoutError(f"no line with {what!r} within the guard of {GUARD_S} s")


def _helper(role: str, *args: str) -> tuple[subprocess.Popen[str], queue.Queue[str | None]]:
    """Start a helper process (another python-can bus on vcan0); returns once it is ready."""
    process = subprocess.Popen(
        [sys.executable, "-m", GUEST_MODULE, role, *args],
        cwd=REPO,
        stdout=subprocess.PIPE,
        text=True,
    )
    assert process.stdout is not None
    lines = _lines(process.stdout)
    _wait_line(lines, "ready", time.monotonic() + GUARD_S)
    return process, lines


def _helper_result(process: subprocess.Popen[str], lines: queue.Queue[str | None]) -> Any:
    result = _wait_line(lines, "{", time.monotonic() + GUARD_S)
    process.wait(timeout=GUARD_S)
    return json.loads(result)


def guest_af_can() -> dict[str, Any]:
    """A raw AF_CAN socket binds vcan0; the bus resolver picks socketcan on it by default."""
    import socket

    from bridge.bus import resolve_bus, socketcan_status

    with socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW) as sock:
        sock.bind((VCAN,))
        bound = sock.getsockname()
    choice = resolve_bus()
    return {
        "bound": list(bound) if isinstance(bound, tuple) else bound,
        "socketcan_status": list(socketcan_status(VCAN)),
        "default_interface": choice.interface,
        "default_channel": choice.channel,
    }


def guest_candump() -> dict[str, Any]:
    """``candump -L vcan0`` captures what a python-can socketcan bus sends."""
    dump = subprocess.Popen(
        ["stdbuf", "-oL", "candump", "-L", VCAN], stdout=subprocess.PIPE, text=True
    )
    assert dump.stdout is not None
    lines = _lines(dump.stdout)
    deadline_s = time.monotonic() + GUARD_S
    captured: list[str] = []
    try:
        with _open_vcan() as bus:
            # candump has no "listening" signal: send the start marker until it shows up
            while True:
                _send(bus, MARK_START, b"\x01")
                try:
                    line = lines.get(timeout=0.2)
                except queue.Empty:
                    if time.monotonic() > deadline_s:
                        raise TimeoutError("candump never printed the start marker") from None
                    continue
                if line is None:
                    raise EOFError("candump ended (see stderr)")
                captured.append(line)
                break
            for frame in codec_frames():
                _send(bus, frame.cob_id, frame.encode())
            _send(bus, MARK_END, b"\x02")
            while f"{MARK_END:03X}#" not in captured[-1]:
                captured.append(_wait_line(lines, "", deadline_s))
    finally:
        dump.terminate()
        dump.wait(timeout=GUARD_S)
    return {"log": captured}


def guest_two_processes() -> dict[str, Any]:
    """Codec frames sent on one socketcan bus, received by a bus in another process."""
    frames = codec_frames()
    receiver, lines = _helper("receive", str(len(frames)))
    with _open_vcan() as bus:
        for frame in frames:
            _send(bus, frame.cob_id, frame.encode())
    return {"received": _helper_result(receiver, lines)}


def guest_injections() -> dict[str, Any]:
    """cansend injects BIS_PROC1 frames (one with a bad CRC) into a node endpoint's bus."""
    receiver, lines = _helper("endpoint-receive", str(len(INJECTIONS)))
    for data, _expected in INJECTIONS:
        subprocess.run(["cansend", VCAN, f"{COB_BIS_PROC1:03X}#{data.hex()}"], check=True)
    return _helper_result(receiver, lines)


def _start_candump(path: Path, bus: Any) -> subprocess.Popen[bytes]:
    """``candump -L vcan0`` into ``path``, returned once it has logged the start marker."""
    dump = subprocess.Popen(
        ["stdbuf", "-oL", "candump", "-L", VCAN], stdout=path.open("w"), stderr=subprocess.PIPE
    )
    deadline_s = time.monotonic() + GUARD_S
    while f"{MARK_START:03X}#" not in path.read_text():
        if dump.poll() is not None or time.monotonic() > deadline_s:
            raise RuntimeError(
                f"candump did not start: {dump.stderr.read().decode() if dump.stderr else ''}"
            )
        _send(bus, MARK_START, b"\x01")
        time.sleep(0.1)
    return dump


def _stop_candump(dump: subprocess.Popen[bytes], path: Path, bus: Any) -> None:
    _send(bus, MARK_END, b"\x02")
    deadline_s = time.monotonic() + GUARD_S
    while f"{MARK_END:03X}#" not in path.read_text() and time.monotonic() < deadline_s:
        time.sleep(0.1)
    dump.terminate()
    dump.wait(timeout=GUARD_S)


def session_commands(controller: str, minutes: float, out: Path) -> dict[str, list[str]]:
    """The user's two commands on vcan0 (README), with timeouts for the slow emulated CPU."""
    bus = ["--interface", "socketcan", "--channel", VCAN, "--can-profile", "classic"]
    return {
        "controller": [
            "tiva-controller",
            "--controller",
            controller,
            "--out",
            str(out / "controller"),
            "--start-timeout-s",
            "600",
            "--heartbeat-timeout-s",
            "120",
            *bus,
        ],
        "emulator": [
            "tiva-emulator",
            "--minutes",
            str(minutes),
            "--out",
            str(out / "emulator"),
            "--ack-timeout-s",
            "120",
            "--startup-timeout-s",
            "600",
            *bus,
        ],
    }


#: the sessions the guest runs: (controller, simulated minutes, inject bad frames)
SESSIONS: Final = (("pid", 1.0, True), ("mmpc", 0.5, False))
#: the fields of the in-process loop's ticks that the sessions' records must equal
REFERENCE_FIELDS: Final = (
    "t_s",
    "commanded_propofol_ul_h",
    "commanded_remifentanil_ul_h",
    "commanded_propofol_mg_s",
    "bis_true",
    "delivered_propofol_mg_s",
)


def _vm_out() -> Path:
    import os

    return Path(os.environ["TIVA_HIL_VM_OUT"])


def role_reference(covariates_json: str) -> None:
    """The in-process closed loop (``tiva_hil.closed_loop``) of every session, on the guest's
    CPU (the last bits of libm and numpy's SIMD loops differ between CPUs), as JSON, for the
    nominal patient of ``covariates_json`` (the fields of ``Covariates``, ``sex`` by name)."""
    from controllers.registry import make_controller
    from patient_emulator.models.pk import Covariates, Sex
    from patient_emulator.models.spec import nominal_spec
    from tiva_hil.closed_loop import LoopSettings, run_closed_loop

    fields = json.loads(covariates_json)
    spec = nominal_spec(Covariates(**{**fields, "sex": Sex[fields["sex"]]}))
    for controller, minutes, _inject in SESSIONS:
        loop = run_closed_loop(
            spec,
            make_controller(controller, spec),  # type: ignore[arg-type]
            LoopSettings(duration_s=60.0 * minutes),
        )
        ticks = [{k: getattr(t, k) for k in REFERENCE_FIELDS} for t in loop.ticks]
        (_vm_out() / f"reference-{controller}.json").write_text(json.dumps(ticks))


def role_sessions() -> None:
    """Every session of :data:`SESSIONS`, one after the other."""
    for controller, minutes, inject in SESSIONS:
        run_session(controller, minutes, inject)


def run_session(controller: str, minutes: float, inject: bool) -> None:
    """A lockstep session: the controller and the emulator as two processes on vcan0, captured
    by candump; with ``inject``, cansend puts a bad-CRC and a wrong-counter BIS_PROC2 in it.

    Leaves ``$TIVA_HIL_VM_OUT/<controller>/``: the processes' folders and logs, ``candump.log``,
    ``injected.json`` and ``exit_codes.json``.
    """
    out = _vm_out() / controller
    out.mkdir(parents=True)
    with _open_vcan() as bus:
        dump = _start_candump(out / "candump.log", bus)
        injector = (
            subprocess.Popen(
                [sys.executable, "-m", GUEST_MODULE, "inject"], stdout=subprocess.PIPE, text=True
            )
            if inject
            else None
        )
        processes = {
            name: subprocess.Popen(
                argv,
                stdout=(out / f"{name}.log").open("w"),
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
            )
            for name, argv in session_commands(controller, minutes, out).items()
        }
        exit_codes = {name: p.wait(timeout=900) for name, p in processes.items()}
        if injector is not None:
            output, _ = injector.communicate(timeout=GUARD_S)
            (out / "injected.json").write_text(output)
        _stop_candump(dump, out / "candump.log", bus)
    (out / "exit_codes.json").write_text(json.dumps(exit_codes))


#: the secure session: PID, simulated minutes, the rogue's attack and its start (s)
SECURE_SESSION: Final = ("pid", 0.5, "takeover", 10.0)
ROGUE: Final = REPO / "tests" / "rogue_node.py"


def role_secure_session() -> None:
    """A lockstep session of the secure profile on vcan0 (CAN FD, MTU 72), keyed by a 0600 file
    of the guest, while the rogue node (``tests/rogue_node.py``: python-can's own SocketCAN
    bus, the DBC, no key) takes over the propofol pump's PUMP_CMD stream; captured by candump.

    Leaves ``$TIVA_HIL_VM_OUT/secure/``: the processes' folders and logs, ``candump.log``,
    ``rogue.json``, ``exit_codes.json`` and a copy of the key (``key.hex``, for the host's
    independent MAC check).
    """
    import os
    import signal

    from bridge.secure_bus import create_key_file

    controller, minutes, attack, at_s = SECURE_SESSION
    out = _vm_out() / "secure"
    out.mkdir(parents=True)
    key_file = Path("/tmp/tiva-can.key")  # the guest's own file system: mode and owner hold
    key = create_key_file(key_file)
    (out / "key.hex").write_text(key.hex())
    secure = ["--can-profile", "secure", "--key-file", str(key_file)]
    with _open_vcan() as bus:
        dump = _start_candump(out / "candump.log", bus)
        rogue = subprocess.Popen(
            [
                *(sys.executable, str(ROGUE), "--interface", "socketcan", "--channel", VCAN),
                *("--attack", attack, "--at-s", str(at_s), "--for-s", "600"),
            ],
            stdout=subprocess.PIPE,
            stderr=(out / "rogue.log").open("w"),
            text=True,
        )
        assert rogue.stdout is not None and rogue.stdout.readline().strip() == "READY"
        commands = session_commands(controller, minutes, out)
        processes = {
            name: subprocess.Popen(
                [*argv[: argv.index("--can-profile")], *secure],
                stdout=(out / f"{name}.log").open("w"),
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                env={**os.environ},
            )
            for name, argv in commands.items()
        }
        exit_codes = {name: p.wait(timeout=900) for name, p in processes.items()}
        rogue.send_signal(signal.SIGTERM)
        output, _ = rogue.communicate(timeout=GUARD_S)
        (out / "rogue.json").write_text(output.strip().splitlines()[-1])
        _stop_candump(dump, out / "candump.log", bus)
    (out / "exit_codes.json").write_text(json.dumps(exit_codes))


#: the stream the injector disturbs (monitor values the controller records, not its input)
INJECT_COB_ID: Final = COB_BIS_PROC2
#: BIS_PROC2 frames to let pass before injecting
INJECT_AFTER: Final = 5
#: how far ahead of the last seen counter the wrong counter is: a sequence error (delta 4..14
#: at the receiver) while up to 7 frames pass between the choice and the arrival
INJECT_JUMP: Final = 11
#: tries of the wrong-counter frame (one that lands with delta 1..3 is taken as a real frame)
INJECT_TRIES: Final = 5


def role_inject() -> None:
    """Helper process: after a few BIS_PROC2 frames of the session, ``cansend`` one with a bad
    CRC, then one whose counter jumps, until an E2E receiver here (following the stream like
    the controller's) sees a sequence error; prints the injected frames and their verdicts."""
    import dataclasses

    peer = E2EReceiver(INJECT_COB_ID)
    last: list[bytes] = []

    def follow(until: bytes | None, count: int = 0) -> RxStatus | None:
        deadline_s = time.monotonic() + 900
        while time.monotonic() < deadline_s:
            msg = bus.recv(timeout=1.0)
            if msg is None:
                continue
            data = bytes(msg.data)
            verdict = peer.check(data)
            if verdict.accepted:
                last[:] = [data]
            if data == until or (until is None and peer.stats.accepted >= count):
                return verdict
        raise TimeoutError("the BIS_PROC2 stream stopped")

    injected: list[tuple[bytes, str]] = []

    def inject(data: bytes) -> None:
        subprocess.run(["cansend", VCAN, f"{INJECT_COB_ID:03X}#{data.hex()}"], check=True)
        verdict = follow(data)
        injected.append((data, "" if verdict is None else verdict.name))

    def latest(counter_step: int) -> bytes:
        frame: Any = decode(INJECT_COB_ID, last[0])
        return dataclasses.replace(frame, counter=(frame.counter + counter_step) % 15).encode()

    with _open_vcan() as bus:
        bus.set_filters([{"can_id": INJECT_COB_ID, "can_mask": 0x7FF, "extended": False}])
        follow(None, INJECT_AFTER)
        inject(_bad_crc(latest(1)))
        for _try in range(INJECT_TRIES):
            while (msg := bus.recv(timeout=0.0)) is not None:  # catch up with the stream
                if peer.check(bytes(msg.data)).accepted:
                    last[:] = [bytes(msg.data)]
            inject(latest(INJECT_JUMP))
            if injected[-1][1] == RxStatus.WRONG_SEQUENCE.name:
                break
    print(
        json.dumps(
            {"frames": [d.hex() for d, _v in injected], "verdicts": [v for _d, v in injected]}
        )
    )


#: the checks the guest runs, by name (hook: add a function returning JSON-able data)
GUEST_CHECKS: Final[dict[str, Callable[[], Any]]] = {
    "af_can": guest_af_can,
    "candump": guest_candump,
    "two_processes": guest_two_processes,
    "injections": guest_injections,
}


def role_receive(count: int) -> None:
    """Helper process: receive ``count`` frames on vcan0, print them as JSON."""
    received: list[dict[str, Any]] = []
    with _open_vcan() as bus:
        print("ready", flush=True)
        deadline_s = time.monotonic() + GUARD_S
        while len(received) < count and time.monotonic() < deadline_s:
            msg = bus.recv(timeout=0.5)
            if msg is not None:
                received.append(_message_json(msg))
    print(json.dumps(received), flush=True)


def role_endpoint_receive(count: int) -> None:
    """Helper process: a ``bridge.node.Endpoint`` consuming BIS_PROC1 on vcan0."""
    from bridge.node import Endpoint

    delivered: list[int] = []
    with _open_vcan() as bus:
        endpoint = Endpoint(bus, name="vm-bis-consumer")
        endpoint.on(COB_BIS_PROC1, lambda rx: delivered.append(_bis_x10(rx.frame)))
        print("ready", flush=True)
        deadline_s = time.monotonic() + GUARD_S
        while endpoint.counts.received < count and time.monotonic() < deadline_s:
            endpoint.poll(0.5)
        counts = endpoint.counts
        stats = endpoint.receiver(COB_BIS_PROC1).stats
    result = {
        "delivered_bis_x10": delivered,
        "received": counts.received,
        "bad": {kind.name: n for kind, n in counts.bad},
        "e2e": {
            "accepted": stats.accepted,
            "crc_errors": stats.crc_errors,
            "sequence_errors": stats.sequence_errors,
            "sync_drops": stats.sync_drops,
        },
    }
    print(json.dumps(result), flush=True)


def run_checks() -> None:
    """Run every guest check; print ``{name: {"data": ...} or {"error": traceback}}``."""
    results: dict[str, Any] = {}
    for name, check in GUEST_CHECKS.items():
        try:
            results[name] = {"data": check()}
        except Exception:  # reported to the host test of that check
            results[name] = {"error": traceback.format_exc()}
    print(json.dumps(results))


def guest_main(argv: Sequence[str]) -> int:
    role, *args = argv
    if role == "checks":
        run_checks()
    elif role == "receive":
        role_receive(int(args[0]))
    elif role == "endpoint-receive":
        role_endpoint_receive(int(args[0]))
    elif role == "sessions":
        role_sessions()
    elif role == "reference":
        role_reference(args[0])
    elif role == "inject":
        role_inject()
    elif role == "secure-session":
        role_secure_session()
    else:
        raise SystemExit(f"role: {role!r} is not a role of this module")
    return 0


# ---------------------------------------------------------------------------------------------
# host side


def guest_commands(
    *roles: Sequence[str], timeout_s: float = 120.0, background: bool = False
) -> tuple[VmCommand, ...]:
    """Commands that run this module in the guest with the given argument lists (the hook)."""
    return tuple(
        VmCommand(
            (sys.executable, "-m", GUEST_MODULE, *role), timeout_s, str(REPO), background=background
        )
        for role in roles
    )


def vm_commands() -> tuple[VmCommand, ...]:
    """What the VM runs for this module, in one boot: the checks, then the sessions; the
    reference from the start, beside them (host side: it imports ``tiva_hil.session``)."""
    import dataclasses

    from patient_emulator.models.spec import DEFAULT_COVARIATES

    covariates = {**dataclasses.asdict(DEFAULT_COVARIATES), "sex": DEFAULT_COVARIATES.sex.name}
    return (
        *guest_commands(["checks"], timeout_s=900.0),
        *guest_commands(["sessions"], timeout_s=1500.0),
        *guest_commands(["secure-session"], timeout_s=900.0),
        *guest_commands(["reference", json.dumps(covariates)], timeout_s=1500.0, background=True),
    )


@pytest.fixture(scope="module")
def session(vm_run: Callable[[Sequence[VmCommand]], VmSession]) -> VmSession:
    from controllers.registry import make_controller
    from patient_emulator.models.spec import DEFAULT_COVARIATES, nominal_spec

    # the MMPC's solver library is compiled (or found) in the host's cache, which the guest
    # reads: compiling it on the emulated CPU would take minutes; so are the project's modules
    make_controller("mmpc", nominal_spec(DEFAULT_COVARIATES))
    compile_sources(REPO)
    return vm_run(vm_commands())


def _explain(result: VmResult) -> str:
    return (
        f"exit {result.returncode}, timed out {result.timed_out}, {result.elapsed_s:.1f} s\n"
        f"stdout:\n{result.stdout[-3000:]}\nstderr:\n{result.stderr[-3000:]}"
    )


@pytest.fixture(scope="module")
def checks(session: VmSession) -> dict[str, Any]:
    result = session.results[0]
    assert result.ok, _explain(result)
    return dict(json.loads(result.stdout.splitlines()[-1]))


@pytest.fixture(scope="module")
def sessions_out(session: VmSession) -> Path:
    """The folder where the guest left the sessions (``<controller>/``, ``reference-*.json``)."""
    for result in session.results[1:]:  # the sessions and the in-process reference
        assert result.ok, _explain(result)
    assert session.writable is not None
    return session.writable


def _check(checks: dict[str, Any], name: str) -> Any:
    outcome = checks[name]
    assert "error" not in outcome, f"guest check {name} failed in the VM:\n{outcome['error']}"
    return outcome["data"]


def _frames_of(messages: Iterator[tuple[int, bytes]]) -> list[tuple[int, bytes]]:
    return [(cob_id, data) for cob_id, data in messages if cob_id not in (MARK_START, MARK_END)]


def _assert_decodes_as_sent(received: list[tuple[int, bytes]]) -> None:
    """The frames equal what was sent, decode with protocols and with the DBC (cantools)."""
    from protocols.descriptions import load_dbc

    sent: list[Any] = codec_frames()
    assert received == [(f.cob_id, f.encode()) for f in sent]
    receivers: dict[int, E2EReceiver] = {}
    db = load_dbc()
    for (cob_id, data), frame in zip(received, sent, strict=True):
        rx = receivers.setdefault(cob_id, E2EReceiver(cob_id))
        assert rx.check(data) is RxStatus.OK
        assert decode(cob_id, data) == frame
        physical: Any = db.decode_message(cob_id, data, decode_choices=False)
        raw: Any = db.decode_message(cob_id, data, decode_choices=False, scaling=False)
        assert physical["counter"] == frame.counter
        for name, value in physical.items():
            if name in ("crc", "counter", "data_id_nibble", "reserved"):
                continue
            expected = getattr(frame, name)  # the DBC's names are the codec's (README)
            if expected is None:
                assert raw[name] == NO_VALUE, (frame, name)
            else:
                assert value == pytest.approx(float(expected)), (frame, name)


def test_the_vm_runs_a_socketcan_kernel_with_vcan0_up(session: VmSession) -> None:
    assert session.kernel_release.endswith("-amd64")
    assert int(session.vcan_flags, 16) & 0x1, f"vcan0 flags {session.vcan_flags}: not IFF_UP"


def test_an_af_can_socket_binds_vcan0(checks: dict[str, Any]) -> None:
    data = _check(checks, "af_can")
    assert data["bound"] == [VCAN]
    assert data["socketcan_status"][0] is True, data["socketcan_status"]


def test_the_default_bus_is_socketcan_on_vcan0_when_it_is_up(checks: dict[str, Any]) -> None:
    data = _check(checks, "af_can")
    assert (data["default_interface"], data["default_channel"]) == ("socketcan", VCAN)


def test_candump_captures_what_python_can_sends(checks: dict[str, Any], tmp_path: Path) -> None:
    import can

    log = tmp_path / "candump.log"
    log.write_text("".join(_check(checks, "candump")["log"]))
    messages = list(can.LogReader(log))  # python-can's own parser of candump -L lines
    assert all(m.channel == VCAN and not m.is_extended_id for m in messages)
    assert messages[0].arbitration_id == MARK_START
    assert messages[-1].arbitration_id == MARK_END
    _assert_decodes_as_sent(_frames_of((m.arbitration_id, bytes(m.data)) for m in messages))


def test_codec_frames_cross_from_one_process_to_another(checks: dict[str, Any]) -> None:
    received = _check(checks, "two_processes")["received"]
    assert not any(m["extended"] or m["remote"] or m["error"] for m in received)
    _assert_decodes_as_sent([(m["id"], bytes.fromhex(m["data"])) for m in received])


def test_injected_bad_frames_are_counted_and_the_stream_goes_on(checks: dict[str, Any]) -> None:
    data = _check(checks, "injections")
    expected = [_bis_x10(decode(COB_BIS_PROC1, d)) for d, what in INJECTIONS if what == "delivered"]
    assert data["delivered_bis_x10"] == expected == [450, 460, 490]
    assert data["received"] == len(INJECTIONS)
    assert data["bad"] == {"CRC": 1, "SEQUENCE": 1, "SYNCING": 1}
    assert data["e2e"] == {"accepted": 3, "crc_errors": 1, "sequence_errors": 1, "sync_drops": 1}


if __name__ == "__main__":
    raise SystemExit(guest_main(sys.argv[1:]))


# ---------------------------------------------------------------------------------------------
# the two-process sessions (tiva-controller and tiva-emulator on vcan0)


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def _capture(out: Path) -> list[tuple[int, bytes]]:
    import can

    messages = list(can.LogReader(out / "candump.log"))
    assert all(m.channel == VCAN and not m.is_extended_id for m in messages)
    return _frames_of((m.arbitration_id, bytes(m.data)) for m in messages)


def _injected(out: Path) -> list[bytes]:
    path = out / "injected.json"
    if not path.exists():
        return []
    return [bytes.fromhex(h) for h in json.loads(path.read_text())["frames"]]


def _split_injected(
    capture: list[tuple[int, bytes]], injected: list[bytes]
) -> tuple[list[tuple[int, bytes]], list[int]]:
    """The capture without the injected frames, and their positions in it. The injected frames
    are sent in order; the first (bad CRC) matches no real frame, and a real frame with the
    bytes of a later one (same values, same counter a cycle earlier) comes before the first."""
    pending = list(injected)
    kept: list[tuple[int, bytes]] = []
    positions: list[int] = []
    for index, (cob_id, data) in enumerate(capture):
        if pending and cob_id == INJECT_COB_ID and data == pending[0]:
            positions.append(index)
            pending.pop(0)
        else:
            kept.append((cob_id, data))
    assert not pending, f"injected frames missing from the capture: {[d.hex() for d in pending]}"
    return kept, positions


@pytest.mark.parametrize(("controller", "minutes", "inject"), SESSIONS)
def test_a_lockstep_session_on_vcan0_equals_the_in_process_loop(
    sessions_out: Path, controller: str, minutes: float, inject: bool
) -> None:
    out = sessions_out / controller
    exit_codes = json.loads((out / "exit_codes.json").read_text())
    assert exit_codes == {"controller": 0, "emulator": 0}, (out / "controller.log").read_text()
    summary = json.loads((out / "controller" / "controller.json").read_text())
    assert summary["clock_mode"] == "LOCKSTEP"
    assert summary["reason"] == f"SIM_CLOCK finished at t = {60 * minutes:g} s"
    reference = json.loads((sessions_out / f"reference-{controller}.json").read_text())
    steps = _rows(out / "controller" / "controller_steps.csv")
    emulator = _rows(out / "emulator" / "emulator.csv")
    assert len(reference) == len(steps) == len(emulator) == 60 * minutes + 1
    for tick, step, emu in zip(reference, steps, emulator, strict=True):
        t_s = tick["t_s"]
        assert t_s == float(step["t_s"]) == float(emu["t_s"])
        assert tick["commanded_propofol_ul_h"] == int(step["propofol_rate_ul_h"]), t_s
        assert tick["commanded_remifentanil_ul_h"] == int(step["remifentanil_rate_ul_h"]), t_s
        assert tick["commanded_propofol_mg_s"] == float(step["propofol_mg_s"]), t_s
        assert tick["bis_true"] == float(emu["bis_true"]), t_s
        assert tick["delivered_propofol_mg_s"] == float(emu["delivered_propofol_mg_s"]), t_s
    assert max(int(r["propofol_rate_ul_h"]) for r in steps) > 0  # it did dose


@pytest.mark.parametrize(("controller", "minutes", "inject"), SESSIONS)
def test_the_candump_capture_of_a_session_decodes_with_valid_e2e(
    sessions_out: Path, controller: str, minutes: float, inject: bool
) -> None:
    from protocols.descriptions import load_dbc
    from protocols.ids import COB_SIM_CLOCK, E2E_COB_IDS, is_sdo

    out = sessions_out / controller
    injected = _injected(out)
    assert len(injected) == (2 if inject else 0)
    frames, _positions = _split_injected(_capture(out), injected)
    db = load_dbc()
    receivers: dict[int, E2EReceiver] = {}
    clocks_ms: list[int] = []
    plain = 0
    for cob_id, data in frames:
        if cob_id in E2E_COB_IDS:
            status = receivers.setdefault(cob_id, E2EReceiver(cob_id)).check(data)
            assert status is RxStatus.OK, (hex(cob_id), data.hex(), status)
            frame: Any = decode(cob_id, data)
            signals: Any = db.decode_message(cob_id, data, decode_choices=False)
            assert signals["counter"] == frame.counter
            if cob_id == COB_SIM_CLOCK:
                clocks_ms.append(signals["t_ms"])
        elif not is_sdo(cob_id):
            decode(cob_id, data)  # NMT, EMCY, heartbeat: plain CiA 301, must decode
            plain += 1
    duration_ms = int(60_000 * minutes)
    assert clocks_ms == [*range(0, duration_ms + 1, 1000), duration_ms]
    assert set(receivers) >= {0x010, 0x011, 0x1A1, 0x1A2, 0x221, 0x222, 0x1B0, 0x2B0}
    assert plain > 0


def test_injected_bad_frames_are_counted_and_ignored_and_the_session_goes_on(
    sessions_out: Path,
) -> None:
    (controller,) = [c for c, _minutes, inject in SESSIONS if inject]
    out = sessions_out / controller
    capture = _capture(out)
    _frames, positions = _split_injected(capture, _injected(out))
    # the host's own E2E receiver over the captured stream, as a peer of the controller's
    peer = E2EReceiver(INJECT_COB_ID)
    verdicts = {
        index: peer.check(data)
        for index, (cob_id, data) in enumerate(capture)
        if cob_id == INJECT_COB_ID
    }
    injected_verdicts = [verdicts[i] for i in positions]
    assert injected_verdicts[0] is RxStatus.CRC_ERROR
    assert injected_verdicts[-1] is RxStatus.WRONG_SEQUENCE
    assert injected_verdicts == [
        RxStatus[v] for v in json.loads((out / "injected.json").read_text())["verdicts"]
    ]
    summary = json.loads((out / "controller" / "controller.json").read_text())
    frames = summary["frames"]
    stats = peer.stats
    expected_bad = {
        "CRC": stats.crc_errors,
        "SEQUENCE": stats.sequence_errors,
        "SYNCING": stats.sync_drops,
    }
    assert frames["bad"] == {k: n for k, n in expected_bad.items() if n}
    assert stats.crc_errors == 1 and stats.sequence_errors >= 1
    assert frames["repeated"] == stats.repeated  # the other streams are clean
    assert frames["lost"] == stats.lost
    emulator = json.loads((out / "emulator" / "emulator_summary.json").read_text())
    assert emulator["bad_frames"] == {}  # it does not consume BIS_PROC2
    assert emulator["exit_code"] == 0 and summary["exit_code"] == 0


# ---------------------------------------------------------------------------------------------
# the VM's preparation (no boot)

#: the lines of modules.dep that the guest's modules need, as depmod wrote them for the
#: Debian 6.1 kernel (the dependency lists in depmod's order)
MODULES_DEP_EXCERPT: Final = """\
kernel/drivers/virtio/virtio_pci.ko: kernel/drivers/virtio/virtio_pci_modern_dev.ko \
kernel/drivers/virtio/virtio_pci_legacy_dev.ko kernel/drivers/virtio/virtio.ko \
kernel/drivers/virtio/virtio_ring.ko
kernel/drivers/virtio/virtio.ko: kernel/drivers/virtio/virtio_ring.ko
kernel/drivers/virtio/virtio_ring.ko:
kernel/drivers/virtio/virtio_pci_modern_dev.ko:
kernel/drivers/virtio/virtio_pci_legacy_dev.ko:
kernel/net/9p/9pnet_virtio.ko: kernel/drivers/virtio/virtio.ko kernel/net/9p/9pnet.ko \
kernel/drivers/virtio/virtio_ring.ko
kernel/net/9p/9pnet.ko:
kernel/fs/9p/9p.ko: kernel/net/9p/9pnet.ko kernel/fs/fscache/fscache.ko kernel/fs/netfs/netfs.ko
kernel/fs/fscache/fscache.ko: kernel/fs/netfs/netfs.ko
kernel/fs/netfs/netfs.ko:
kernel/net/can/can.ko:
kernel/net/can/can-raw.ko: kernel/net/can/can.ko
kernel/drivers/net/can/dev/can-dev.ko:
kernel/drivers/net/can/vcan.ko: kernel/drivers/net/can/dev/can-dev.ko
""".replace(" \\\n", " ")


def test_a_secure_session_on_vcan0_refuses_a_rogue_stock_client(sessions_out: Path) -> None:
    """The secure profile on a real kernel's vcan0 (CAN FD): the session runs to its end while a
    rogue process with python-can's own SocketCAN bus takes over the propofol pump's stream;
    every rogue frame is refused (counted by reason), the pump delivers only what the controller
    commanded, and every frame the session's processes sent verifies with the key, recomputed
    with the `cryptography` package alone from the candump capture."""
    import can
    from cryptography.hazmat.primitives.ciphers import algorithms
    from cryptography.hazmat.primitives.cmac import CMAC

    out = sessions_out / "secure"
    exit_codes = json.loads((out / "exit_codes.json").read_text())
    assert exit_codes == {"controller": 0, "emulator": 0}, (out / "emulator.log").read_text()
    rogue = json.loads((out / "rogue.json").read_text())
    assert rogue["sent"]["classic"] > 0 and rogue["sent"]["forged"] > 0, rogue
    summary = json.loads((out / "emulator" / "emulator_summary.json").read_text())
    security = summary["security"]
    assert {"not-secured", "bad-mac"} <= set(security["refused_by_reason"]), security
    assert security["refused"] == rogue["sent"]["classic"] + rogue["sent"]["forged"]
    assert "SEQUENCE" not in summary["bad_frames"] and summary["dropped_pump_commands"] == 0
    # the pump delivered at most what the controller commanded over the last two ticks (a
    # command acts at the next tick in lockstep), never the rogue's maximum
    steps = _rows(out / "controller" / "controller_steps.csv")
    commanded = {float(r["t_s"]): int(r["propofol_rate_ul_h"]) for r in steps}
    for row in _rows(out / "emulator" / "emulator.csv"):
        t = float(row["t_s"])
        allowed = max((v for ts, v in commanded.items() if t - 2.0 <= ts <= t), default=0)
        assert int(row["propofol_rate_ul_h"]) <= allowed < 1_200_000, t
    key = bytes.fromhex((out / "key.hex").read_text())
    fv: dict[int, int] = {}
    verified = rogue_frames = 0
    for msg in can.LogReader(out / "candump.log"):
        data = bytes(msg.data)
        if msg.arbitration_id in (MARK_START, MARK_END):
            continue
        if not msg.is_fd or len(data) != 20:
            rogue_frames += 1  # the rogue's classic frames
            continue
        cob_id, n = msg.arbitration_id, data[8]
        expected = fv.get(cob_id, 0) + 1
        cmac = CMAC(algorithms.AES(key))
        cmac.update(cob_id.to_bytes(2, "big") + data[:n] + expected.to_bytes(8, "big"))
        if data[12:] == cmac.finalize()[:8]:
            fv[cob_id] = expected
            verified += 1
        else:
            rogue_frames += 1  # a forged one
    assert rogue_frames == rogue["sent"]["classic"] + rogue["sent"]["forged"]
    assert verified > 30 * 10 and {0x010, 0x221, 0x701, 0x1B0} <= set(fv)


def test_the_insmod_order_puts_every_dependency_first() -> None:
    from tests.system.vcan_vm import GUEST_MODULES, module_load_order

    order = [Path(p).stem for p in module_load_order(MODULES_DEP_EXCERPT, GUEST_MODULES)]
    # the order verified by hand on this kernel (the tracker's issue), modern/legacy swapped:
    # depmod lists legacy last, so modprobe (and we) load it first; the two are independent
    assert order == [
        "virtio_ring",
        "virtio",
        "virtio_pci_legacy_dev",
        "virtio_pci_modern_dev",
        "virtio_pci",
        "9pnet",
        "9pnet_virtio",
        "netfs",
        "fscache",
        "9p",
        "can",
        "can-raw",
        "can-dev",
        "vcan",
    ]


def test_a_module_missing_from_modules_dep_is_named() -> None:
    from tests.system.vcan_vm import VmError, module_load_order

    with pytest.raises(VmError, match=r"module 'vcan' is not in modules\.dep"):
        module_load_order("kernel/net/can/can.ko:\n", ["can", "vcan"])


def test_the_static_busybox_check_tells_static_from_dynamic() -> None:
    from tests.system.vcan_vm import BUSYBOX, is_static_elf

    assert not is_static_elf(Path(sys.executable).resolve())  # python is dynamically linked
    assert not is_static_elf(Path(__file__))  # not an ELF file
    if BUSYBOX.exists() and shutil.which("file"):
        # file(1) as a peer of the ELF header check
        report = subprocess.run(["file", "-L", str(BUSYBOX)], capture_output=True, text=True)
        assert is_static_elf(BUSYBOX) is ("statically linked" in report.stdout), report.stdout


def test_the_guest_runner_runs_background_commands_beside_the_others(tmp_path: Path) -> None:
    """The runner (no boot) on this machine: the background command starts first and runs while
    the foreground one waits for it; each result is its own (status, output, duration)."""
    import os

    from tests.system.vcan_vm import _guest_run

    wait = f"for i in $(seq 100); do [ -f {tmp_path}/bg-done ] && break; sleep 0.1; done"
    commands = [
        ("sh", "-c", f"{wait}; [ -f {tmp_path}/bg-done ] && sleep 1 && echo fg"),
        ("sh", "-c", f"echo bg; touch {tmp_path}/bg-done; exit 3"),
        ("sleep", "30"),
        (str(tmp_path / "missing"),),
    ]
    background = [False, True, True, False]
    spec = [
        {"argv": a, "cwd": str(tmp_path), "env": dict(os.environ), "timeout_s": t, "background": b}
        for a, b, t in zip(commands, background, [20.0, 20.0, 0.5, 5.0], strict=True)
    ]
    (tmp_path / "commands.json").write_text(json.dumps(spec))
    assert _guest_run(tmp_path) == 0
    results = [json.loads((tmp_path / f"result-{i}.json").read_text()) for i in range(4)]
    assert [(r["returncode"], r["timed_out"], r["stdout"]) for r in results] == [
        (0, False, "fg\n"),
        (3, False, "bg\n"),
        (None, True, ""),
        (127, False, ""),
    ]
    # the background command ended before the foreground one went on for its second: its
    # duration is its own, not the time until it was waited for
    assert results[1]["elapsed_s"] < results[0]["elapsed_s"] - 0.5
    assert "missing" in results[3]["stderr"]


def test_a_failed_kernel_fetch_says_what_to_do() -> None:
    from tests.system.vcan_vm import VmError, fetch_kernel

    with pytest.raises(VmError, match=r"Run `apt-get update` \(as root\)"):
        fetch_kernel("linux-image-0.0.0-0-amd64")
