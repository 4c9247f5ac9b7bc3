"""tiva_hil.replay: a bus.log written by python-can's logger from frames encoded by protocols/
(with corrupted frames, an unknown COB-ID and an unreadable line) is rebuilt into a recording;
read back with rerun's reader, BIS and rates equal the encoded values and every bad frame is an
event naming its COB-ID."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import can
import numpy as np
import pytest
from rerun.chunk import RrdReader

from bridge.recording import BIS_GUIDE_LINES, Paths, RecordingOptions, SessionRecorder, pump_paths
from protocols import (
    BisFlags,
    BisProc1,
    BisProc2,
    BisProc3,
    ClockMode,
    ClockState,
    E2ECounter,
    Emcy,
    EmcyCode,
    Heartbeat,
    Nmt,
    NmtCommand,
    NmtState,
    PumpAlarm,
    PumpCmd,
    PumpCommand,
    PumpState,
    PumpStatus,
    PumpVolume,
    SimAck,
    SimClock,
)
from protocols.e2e_p11 import e2e_protect
from protocols.ids import NODE_PROPOFOL_PUMP, NODE_REMIFENTANIL_PUMP
from tests.unit import _blueprint
from tests.unit._rrd_read import read_recording, scalars, texts, verify
from tiva_hil import cli
from tiva_hil.replay import replay_log

N_TICKS = 40
T0_WALL_S = 1_765_600_000.0  # the log's epoch timestamps
PUMPS = (NODE_PROPOFOL_PUMP, NODE_REMIFENTANIL_PUMP)
DRUG = {NODE_PROPOFOL_PUMP: "propofol", NODE_REMIFENTANIL_PUMP: "remifentanil"}
CORRUPT_BIS_TICK = 11  # BIS_PROC1 of this tick has a flipped bit: E2E CRC error
UNREADABLE = "this is not a candump line\n"
CONCENTRATION_UG_ML = {"propofol": 20_000.0, "remifentanil": 50.0}  # PROTOCOL.md 4.4 defaults


@dataclass
class Expected:
    bis: dict[float, float]  # t_s -> BIS sent (and not corrupted)
    sqi: dict[float, float]
    reported_ml_h: dict[str, dict[float, float]]
    commanded_ml_h: dict[str, dict[float, float]]
    volume_ml: dict[str, dict[float, float]]
    n_frames: int


class Bus:
    """Frames as a session's bus carries them, E2E counter per stream, into can.Messages."""

    def __init__(self) -> None:
        self.counters: dict[int, E2ECounter] = {}
        self.messages: list[can.Message] = []
        self.wall = T0_WALL_S

    def send(self, frame: object) -> bytes:
        cob_id = frame.cob_id  # type: ignore[attr-defined]
        if hasattr(frame, "counter"):
            counter = self.counters.setdefault(cob_id, E2ECounter())
            frame = counter.stamp(frame)  # type: ignore[type-var]
        data = frame.encode()  # type: ignore[attr-defined]
        self.raw(cob_id, data)
        return data

    def raw(self, cob_id: int, data: bytes, **kwargs: object) -> None:
        self.wall += 1e-3
        self.messages.append(
            can.Message(
                timestamp=self.wall,
                arbitration_id=cob_id,
                data=data,
                is_extended_id=False,
                **kwargs,
            )  # type: ignore[arg-type]
        )


def build_log(path: Path) -> Expected:
    """A 40-tick session: boot, then per tick SIM_CLOCK, pump and monitor PDOs, heartbeats,
    the controller's PUMP_CMD and SIM_ACK; plus the bad frames."""
    rng = np.random.default_rng(3)
    bus = Bus()
    exp = Expected(
        {},
        {},
        {d: {} for d in DRUG.values()},
        {d: {} for d in DRUG.values()},
        {d: {} for d in DRUG.values()},
        0,
    )
    for node in (*PUMPS, 0x30):
        bus.send(Heartbeat(node, NmtState.BOOTUP))
    bus.send(Nmt(NmtCommand.START, 0))
    seq = dict.fromkeys(PUMPS, 0)
    rate = dict.fromkeys(PUMPS, 0)
    for tick in range(N_TICKS):
        t = float(tick)
        bus.wall = T0_WALL_S + tick
        bus.send(SimClock(tick * 1000, ClockMode.LOCKSTEP))
        for node in PUMPS:
            drug = DRUG[node]
            state = PumpState.INFUSING if tick < 30 or node != PUMPS[0] else PumpState.ALARM
            alarms = PumpAlarm(0) if state is PumpState.INFUSING else PumpAlarm.OCCLUSION
            bus.send(PumpStatus(node, state, alarms, rate[node], seq[node]))
            exp.reported_ml_h[drug][t] = rate[node] / 1000
            volume_ul = 37 * tick * (1 + (node == PUMPS[1]))
            bus.send(PumpVolume(node, volume_ul, 500))
            exp.volume_ml[drug][t] = volume_ul / 1000
        bis = round(float(rng.uniform(30, 95)), 1)
        sqi = round(float(rng.uniform(50, 100)), 1)
        data = bus.send(BisProc1.from_physical(bis, sqi, 0.0))
        if tick == CORRUPT_BIS_TICK:  # the frame on the wire has a flipped bit
            bus.messages[-1].data = bytearray(data[:3] + bytes([data[3] ^ 0x04]) + data[4:])
        else:
            exp.bis[t], exp.sqi[t] = bis, sqi
        bus.send(BisProc2.from_physical(3.1, 15.2, 60.0))
        bus.send(BisProc3(BisFlags.BIS_VALID, 0, 1200))
        for node in (*PUMPS, 0x30):
            bus.send(Heartbeat(node, NmtState.OPERATIONAL))
        # the controller: a new rate every 4 ticks, KEEPALIVE otherwise
        for node in PUMPS:
            drug = DRUG[node]
            if tick % 4 == 0:
                seq[node] += 1
                rate[node] = int(rng.integers(0, 1_200_000))
                bus.send(PumpCmd.set_rate(node, seq[node], rate[node]))
            else:
                bus.send(PumpCmd(node, PumpCommand.KEEPALIVE, seq[node]))
            exp.commanded_ml_h[drug][t] = rate[node] / 1000
        bus.send(Heartbeat(0x01, NmtState.OPERATIONAL))
        bus.send(SimAck(tick * 1000, 0x01))
        if tick == 5:  # a repeat of the last SIM_ACK (same counter): ignored, not an error
            bus.raw(0x011, bytes(bus.messages[-1].data))
        if tick == 20:
            bus.raw(0x123, bytes(8))  # unknown COB-ID
            bad = bytearray(8)  # PUMP_CMD with a valid E2E header and Command 9
            bad[2], bad[3] = 9, seq[PUMPS[0]]
            e2e_protect(bad, 0x221, bus.counters[0x221].next())
            bus.raw(0x099, bytes([0x10, 0x81, 0x00, 0, 0, 0, 0, 0]))  # EMCY node 0x19
            bus.raw(0x221, bytes(bad))
        if tick == 25:
            bus.send(Emcy(NODE_PROPOFOL_PUMP, EmcyCode.HEARTBEAT, 1))
            bus.messages.append(can.Message(timestamp=bus.wall, is_error_frame=True))
    bus.send(SimClock(N_TICKS * 1000, ClockMode.LOCKSTEP, ClockState.FINISHED))
    with can.Logger(path) as logger:  # python-can picks CanutilsLogWriter for .log
        for message in bus.messages:
            logger.on_message_received(message)
    with path.open("a") as f:
        f.write(UNREADABLE)
    exp.n_frames = len(bus.messages)
    return exp


@pytest.fixture(scope="module")
def replayed(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Expected, object]:
    folder = tmp_path_factory.mktemp("session")
    expected = build_log(folder / "bus.log")
    summary = replay_log(folder / "bus.log", folder / "replay.rrd")
    return folder, expected, summary


def _series(recording: dict, path: str) -> dict[float, float]:
    t, rows = scalars(recording, path)
    assert all(len(r) == 1 for r in rows)
    return dict(zip(t.tolist(), (r[0] for r in rows), strict=True))


def test_the_log_is_a_candump_log_python_can_reads(replayed: tuple) -> None:
    folder, *_ = replayed
    first = (folder / "bus.log").read_text().splitlines()[0]
    assert first.startswith(f"({T0_WALL_S + 1e-3:f}) ") and first.endswith(" vcan0 721#00 R")
    with pytest.raises(ValueError):  # the unreadable line stops python-can's own reader
        list(can.LogReader(folder / "bus.log"))


def test_bis_and_rates_equal_the_encoded_values(replayed: tuple) -> None:
    folder, exp, _ = replayed
    rec = read_recording(folder / "replay.rrd")
    assert _series(rec, Paths.MONITOR_BIS) == exp.bis
    assert CORRUPT_BIS_TICK not in _series(rec, Paths.MONITOR_BIS)
    assert _series(rec, Paths.MONITOR_SQI_PCT) == exp.sqi
    assert set(_series(rec, Paths.MONITOR_BIS_VALID).values()) == {1.0}
    for drug in DRUG.values():
        p = pump_paths(drug)
        assert _series(rec, p.reported_ml_h) == exp.reported_ml_h[drug]
        assert _series(rec, p.commanded_ml_h) == exp.commanded_ml_h[drug]
        assert _series(rec, p.volume_infused_ml) == exp.volume_ml[drug]
        assert set(_series(rec, p.syringe_remaining_ml).values()) == {50.0}
    state = rec[("/" + pump_paths("propofol").state, "StateChange:state")]
    assert [v[0] for v in state.values] == ["INFUSING", "ALARM"]
    assert list(state.sim_ns) == [0, 30 * 10**9]
    assert _series(rec, pump_paths("propofol").alarms)[30.0] == float(PumpAlarm.OCCLUSION)
    # wall time: the log's timestamps
    wall = rec[("/" + Paths.MONITOR_BIS, "Scalars:scalars")].wall_ns
    assert wall[0] // 10**9 == int(T0_WALL_S)


def test_bad_frames_are_events_not_a_crash(replayed: tuple) -> None:
    folder, exp, summary = replayed
    rec = read_recording(folder / "replay.rrd")
    text = texts(rec, "events/replay", "TextLog:text")
    level = dict(zip(text, texts(rec, "events/replay", "TextLog:level"), strict=True))
    crc = [e for e in text if e.startswith("COB-ID 0x1B0: E2E CRC_ERROR")]
    unknown = [e for e in text if e.startswith("COB-ID 0x123")]
    command = [e for e in text if e.startswith("COB-ID 0x221: command = 9")]
    unreadable = [e for e in text if "not a candump line" in e]
    assert len(crc) == len(unknown) == len(command) == len(unreadable) == 1, text
    assert {level[e] for e in (*crc, *unknown, *command, *unreadable)} == {"WARN"}
    assert "CAN error frame" in text
    assert any(e.startswith("EMCY node 0x21: 0x8130 (HEARTBEAT)") for e in text)
    assert any(e.startswith("EMCY node 0x19: 0x8110") for e in text)  # decoded, not ours
    assert "NMT START to all nodes" in text and "node 0x30 boot-up" in text
    assert any("alarms: OCCLUSION" in e for e in text)
    assert "SIM_CLOCK: session finished at 40 s" in text
    crc_time = rec[("/events/replay", "TextLog:text")].sim_ns[text.index(crc[0])]
    assert crc_time == CORRUPT_BIS_TICK * 10**9
    assert summary.frames == exp.n_frames
    assert summary.repeated == 1
    assert dict(summary.bad) == {
        "CRC_ERROR": 1,
        "unknown-cob-id": 1,
        "decode": 1,
        "error-frame": 1,
        "unreadable-line": 1,
    }
    assert summary.decoded == exp.n_frames - 1 - 4  # the repeat, 4 bad frames
    assert summary.events == len(text)


def test_the_replay_verifies(replayed: tuple) -> None:
    folder, *_ = replayed
    result = verify(folder / "replay.rrd")
    assert result.returncode == 0, result.stderr


def test_replay_agrees_with_the_live_recording(replayed: tuple, tmp_path: Path) -> None:
    """The emulator's live monitor BIS and the controller's commanded rates, logged through the
    recorder, equal what the replay rebuilt from the same session's bus."""
    folder, exp, _ = replayed
    with SessionRecorder(tmp_path, "emulator", RecordingOptions(flush_every_steps=9)) as emu:
        for t in range(N_TICKS):
            emu.log_emulator_step(
                float(t),
                bis_true=0.0,
                ce_propofol_ug_ml=0.0,
                cp_propofol_ug_ml=0.0,
                ce_remifentanil_ng_ml=0.0,
                cp_remifentanil_ng_ml=0.0,
                theta_true=(1, 1, 1),
                delivered_propofol_mg_s=0.0,
                delivered_remifentanil_ug_s=0.0,
                delivered_propofol_ml_h=0.0,
                delivered_remifentanil_ml_h=0.0,
                propofol_state="INFUSING",
                remifentanil_state="INFUSING",
                propofol_alarms=0,
                remifentanil_alarms=0,
                monitor_bis=exp.bis.get(float(t)),
                sqi_pct=exp.sqi.get(float(t)),
                bis_valid=True,
            )
    with SessionRecorder(tmp_path, "controller") as ctrl:
        for t in range(N_TICKS):
            ctrl.log_controller_step(
                float(t),
                bis_measured=exp.bis.get(float(t)),
                propofol_mg_s=0.0,
                remifentanil_ug_s=0.0,
                propofol_ml_h=exp.commanded_ml_h["propofol"][float(t)],
                remifentanil_ml_h=exp.commanded_ml_h["remifentanil"][float(t)],
            )
    live = {
        **read_recording(tmp_path / "emulator.rrd"),
        **read_recording(tmp_path / "controller.rrd"),
    }
    replay = read_recording(folder / "replay.rrd")
    for path in (
        Paths.MONITOR_BIS,
        Paths.MONITOR_SQI_PCT,
        pump_paths("propofol").commanded_ml_h,
        pump_paths("remifentanil").commanded_ml_h,
    ):
        assert _series(replay, path) == _series(live, path), path


def test_cli_replay(replayed: tuple, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    folder, exp, _ = replayed
    out = tmp_path / "session.rrd"
    assert cli.main(["replay", str(folder / "bus.log"), "--out", str(out), "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert f"{exp.n_frames} frames" in printed and "5 bad" in printed
    assert _series(read_recording(out), Paths.MONITOR_BIS) == exp.bis
    assert cli.main(["replay", str(tmp_path / "none.log")]) == 2
    assert "is not a file" in capsys.readouterr().err


def test_other_python_can_formats_are_read(tmp_path: Path) -> None:
    """An .asc log (python-can's ASCWriter) replays through can.LogReader."""
    bus = Bus()
    bus.send(SimClock(7000, ClockMode.LOCKSTEP))
    bus.send(BisProc1.from_physical(47.3, 92.0, 0.0))
    with can.Logger(tmp_path / "bus.asc") as logger:
        for message in bus.messages:
            logger.on_message_received(message)
    summary = replay_log(tmp_path / "bus.asc", tmp_path / "out.rrd")
    assert summary.decoded == 2 and summary.n_bad == 0
    assert _series(read_recording(tmp_path / "out.rrd"), Paths.MONITOR_BIS) == {7.0: 47.3}


def test_progress_bar_counts_every_line(
    replayed: tuple, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    folder, *_ = replayed
    n_lines = len((folder / "bus.log").read_text().splitlines())
    replay_log(folder / "bus.log", tmp_path / "out.rrd", progress=True)
    err = capsys.readouterr().err
    assert f"{n_lines}/{n_lines}" in err and "bus.log" in err


def test_the_replay_has_the_live_blueprint_and_data_in_every_clinician_view(
    replayed: tuple,
) -> None:
    """Opened alone, a replay shows its data in the Clinician tab: every view of that tab but
    the patient's concentrations (no frame carries them) has an entity of the replay."""
    folder, exp, _ = replayed
    rec = read_recording(folder / "replay.rrd")
    entities = {entity for entity, _ in rec}
    clinician = _blueprint.tab("Clinician")
    empty = [v.name for v in _blueprint.views(clinician) if not _blueprint.shown(v, entities)]
    assert empty == ["Propofol Ce, Cp (ug/mL)", "Remifentanil Ce, Cp (ng/mL)"]
    reader = RrdReader(folder / "replay.rrd")
    (store,) = reader.blueprints()
    names = set()
    for chunk in reader.stream(store=store):
        batch = chunk.to_record_batch()
        for column in batch.schema.names:
            if column.endswith(":display_name"):
                names.update(v[0] for v in batch.column(column).to_pylist() if v)
    assert {"Clinician", "Control engineer", "Devices"} | {
        v.name for v in _blueprint.views(clinician)
    } <= names
    # the monitor's BIS, where it marks it valid, is the measured BIS; the guide lines with it
    assert _series(rec, Paths.BIS_MEASURED) == exp.bis
    _, band = scalars(rec, Paths.BIS_TARGET_BAND)
    assert band and all(b == list(BIS_GUIDE_LINES) for b in band)
    # the commanded rates in mg/s and ug/s through the default concentrations (no SDO here)
    for drug, path in (
        ("propofol", Paths.COMMANDED_PROPOFOL_MG_S),
        ("remifentanil", Paths.COMMANDED_REMIFENTANIL_UG_S),
    ):
        concentration = CONCENTRATION_UG_ML[drug]
        per = 1000.0 if drug == "propofol" else 1.0  # ug/s -> mg/s
        expected = {
            t: ml_h * 1000.0 * concentration / 3.6e6 / per
            for t, ml_h in exp.commanded_ml_h[drug].items()
        }
        assert _series(rec, path) == pytest.approx(expected, rel=1e-12), drug


def test_the_concentration_read_over_sdo_converts_the_rates(tmp_path: Path) -> None:
    """The pump's SDO upload response of its concentration (0x2001) sets the mg/s of its
    volume rate: 10 mg/mL instead of the default 20, 1 mg/s where the default gives 2."""
    bus = Bus()
    bus.send(SimClock(0, ClockMode.LOCKSTEP))
    bus.raw(0x5A1, bytes([0x4B, 0x01, 0x20, 0x00, 0x10, 0x27, 0x00, 0x00]))  # 10000 ug/mL
    bus.send(PumpCmd.set_rate(NODE_PROPOFOL_PUMP, 1, 360_000))  # 360 mL/h
    bus.send(PumpCmd.set_rate(NODE_REMIFENTANIL_PUMP, 1, 360_000))
    bus.send(SimClock(1000, ClockMode.LOCKSTEP))
    bus.raw(0x5A1, bytes([0x43, 0x00, 0x20, 0x00, 0x01, 0x00, 0x00, 0x00]))  # drug code: ignored
    bus.send(PumpCmd(NODE_PROPOFOL_PUMP, PumpCommand.KEEPALIVE, 1))
    with can.Logger(tmp_path / "bus.log") as logger:
        for message in bus.messages:
            logger.on_message_received(message)
    summary = replay_log(tmp_path / "bus.log", tmp_path / "replay.rrd")
    assert summary.sdo == 2 and summary.n_bad == 0
    rec = read_recording(tmp_path / "replay.rrd")
    assert _series(rec, Paths.COMMANDED_PROPOFOL_MG_S) == {0.0: 1.0, 1.0: 1.0}
    # the remifentanil pump's default, 50 ug/mL: 360 mL/h = 5 ug/s
    assert _series(rec, Paths.COMMANDED_REMIFENTANIL_UG_S) == {0.0: pytest.approx(5.0)}
