"""The DBC and the EDS files against the codec, with cantools and canopen as peers."""

from __future__ import annotations

import math
from typing import Any

import canopen
import cantools
import pytest
from hypothesis import given
from hypothesis import strategies as st

from protocols import descriptions
from protocols.descriptions import (
    BIS_MONITOR_EDS,
    DBC,
    SYRINGE_PUMP_EDS,
    bis_monitor_object_dictionary,
    load_dbc,
    pump_object_dictionary,
)
from protocols.e2e_p11 import e2e_protect
from protocols.errors import DecodeError
from protocols.frames import (
    Emcy,
    Heartbeat,
    Nmt,
    NmtCommand,
    NmtState,
    PumpCmd,
    PumpCommand,
    decode,
)
from protocols.ids import E2E_COB_IDS, NODE_BIS_MONITOR, PUMP_NODE_IDS
from tests.unit._protocol_frames import E2E_FRAME_STRATEGIES, e2e_frames, pump_cmds

DB = load_dbc()
ALL_DEVICE_NODES = (0x21, 0x22, 0x30)
#: the TIVA-CAN process frames (E2E-protected); the DBC names the CiA 301 frames of the bus too
E2E_MESSAGES = [m for m in DB.messages if m.frame_id in E2E_COB_IDS]
#: the CiA 301 frames on our bus (PROTOCOL.md section 1): COB-ID -> DBC name
CIA_301_FRAMES = {
    0x000: "NMT",
    **{
        0x700 + n: f"HEARTBEAT_{name}"
        for n, name in ((0x01, "CONTROLLER"), (0x21, "PROPOFOL"), (0x22, "REMIFENTANIL"))
    },
    0x730: "HEARTBEAT_BIS_MONITOR",
    **{
        base + n: f"{kind}_{name}"
        for n, name in ((0x21, "PROPOFOL"), (0x22, "REMIFENTANIL"), (0x30, "BIS_MONITOR"))
        for base, kind in ((0x580, "SDO_TX"), (0x600, "SDO_RX"), (0x080, "EMCY"))
    },
}
E2E_SIGNALS = {"crc": (0, 8), "counter": (8, 4), "data_id_nibble": (12, 4)}
#: DBC signals whose raw value is a codec field of another name (physical name -> wire name)
WIRE_NAMES = {
    "bis": "bis_x10",
    "sqi_pct": "sqi_x10_pct",
    "sr_pct": "sr_x10_pct",
    "emg_db": "emg_x100_db",
    "sef95_hz": "sef95_x100_hz",
    "total_power_db": "total_power_x100_db",
    "syringe_remaining_ml": "syringe_remaining_x10_ml",
    "impedance_ohm": "impedance_raw_ohm",
    "rate_ul_h": "rate_ul_h",
    "bolus_volume_ul": "argument",
}


def _wire_value(frame: Any, data: bytes, signal: str) -> int:
    if signal == "crc":
        return data[0]
    if signal == "data_id_nibble":
        return (frame.cob_id >> 8) & 0x0F
    if signal == "reserved":
        return 0
    if signal == "rate_ul_h" and isinstance(frame, PumpCmd):
        return frame.argument
    return int(getattr(frame, WIRE_NAMES.get(signal, signal)))


def _physical_value(frame: Any, data: bytes, signal: str) -> Any:
    if signal in E2E_SIGNALS or signal == "reserved":
        return _wire_value(frame, data, signal)
    return getattr(frame, signal)


# --- the DBC ---------------------------------------------------------------------------------


def test_dbc_describes_exactly_the_e2e_frames() -> None:
    assert {m.frame_id for m in E2E_MESSAGES} == E2E_COB_IDS
    for message in E2E_MESSAGES:
        assert message.length == 8 and not message.is_extended_frame
        for signal in message.signals:
            assert signal.byte_order == "little_endian" and not signal.is_signed
        layout = {s.name: (s.start, s.length) for s in message.signals}
        assert {k: layout[k] for k in E2E_SIGNALS} == E2E_SIGNALS
        assert message.get_signal_by_name("counter").maximum == 14


def test_dbc_pump_cmd_is_multiplexed_by_command() -> None:
    for node_id in PUMP_NODE_IDS:
        message = DB.get_message_by_frame_id(0x200 + node_id)
        command = message.get_signal_by_name("command")
        assert command.is_multiplexer
        assert {int(k): str(v) for k, v in command.choices.items()} == {
            c.value: c.name for c in PumpCommand
        }
        assert message.get_signal_by_name("rate_ul_h").multiplexer_ids == [3]
        assert message.get_signal_by_name("bolus_volume_ul").multiplexer_ids == [4]
        assert message.get_signal_by_name("rate_ul_h").unit == "uL/h"


@given(e2e_frames)
def test_cantools_decodes_what_the_codec_encodes(frame: Any) -> None:
    _check_cantools_decodes(frame)


def _check_cantools_decodes(frame: Any) -> None:
    data = frame.encode()
    message = DB.get_message_by_frame_id(frame.cob_id)
    raw = message.decode(data, decode_choices=False, scaling=False)
    assert raw == {name: _wire_value(frame, data, name) for name in raw}
    physical = message.decode(data, decode_choices=True, scaling=True)
    for name, value in physical.items():
        expected = _physical_value(frame, data, name)
        if expected is None:
            assert str(value) == "NO_VALUE", name
        elif hasattr(value, "name"):  # a choice: the codec's enum member name
            assert value.name == expected.name, name
        else:
            assert math.isclose(value, expected, rel_tol=1e-12), name
    always = {s.name for s in message.signals if not s.multiplexer_ids}
    assert set(raw) == always | _mux_signals(frame)


def _raw_range(signal: Any) -> tuple[int, int]:
    """The raw range of a DBC signal; [0|0] means "no range" to cantools, reserved must be 0."""
    if signal.name == "reserved":
        return 0, 0
    if signal.minimum is None:
        return 0, (1 << signal.length) - 1
    return round(signal.minimum / signal.scale), round(signal.maximum / signal.scale)


def _mux_signals(frame: Any) -> set[str]:
    if not isinstance(frame, PumpCmd):
        return set()
    return {PumpCommand.SET_RATE: {"rate_ul_h"}, PumpCommand.BOLUS: {"bolus_volume_ul"}}.get(
        frame.command, set()
    )


@given(e2e_frames)
def test_cantools_encodes_from_physical_values_what_the_codec_encodes(frame: Any) -> None:
    _check_cantools_encodes(frame)


def _check_cantools_encodes(frame: Any) -> None:
    data = frame.encode()
    message = DB.get_message_by_frame_id(frame.cob_id)
    signals = {}
    for signal in message.signals:
        if signal.multiplexer_ids and signal.name not in _mux_signals(frame):
            continue
        value = _physical_value(frame, data, signal.name)
        signals[signal.name] = "NO_VALUE" if value is None else value
    encoded = message.encode(signals, strict=True)
    assert encoded == data
    assert decode(frame.cob_id, encoded) == frame


@pytest.mark.parametrize("command", list(PumpCommand), ids=lambda c: c.name)
@given(data=st.data())
def test_every_pump_command_round_trips_through_cantools(
    command: PumpCommand, data: st.DataObject
) -> None:
    frame = data.draw(pump_cmds(st.just(command)))
    _check_cantools_decodes(frame)
    _check_cantools_encodes(frame)


@st.composite
def _raw_signals(draw: st.DrawFn, message: Any) -> dict[str, int]:
    """Raw values over each DBC signal's [minimum|maximum] (and its choices), all mux branches."""
    mux = None
    values: dict[str, int] = {}
    for signal in message.signals:
        if signal.multiplexer_ids and mux not in signal.multiplexer_ids:
            continue
        lo, hi = _raw_range(signal)
        options = st.integers(lo, hi)
        if signal.choices:
            options = st.one_of(options, st.sampled_from(sorted(int(k) for k in signal.choices)))
        if signal.name == "data_id_nibble":
            options = st.just((message.frame_id >> 8) & 0x0F)
        values[signal.name] = draw(options)
        if signal.is_multiplexer:
            mux = values[signal.name]
    return values


def _with_crc(message: Any, raw: dict[str, int], patch: tuple[str, int] | None = None) -> bytes:
    """cantools-encoded raw signals with the CRC signal set to the value E2E demands.

    ``patch`` = (signal, value) writes a value cantools refuses to encode (out of its range) into
    the signal's bits by hand before the CRC is computed.
    """
    buffer = bytearray(message.encode({**raw, "crc": 0}, scaling=False, strict=False))
    if patch is not None:
        signal = message.get_signal_by_name(patch[0])
        word = int.from_bytes(buffer, "little")
        word &= ~(((1 << signal.length) - 1) << signal.start)
        word |= patch[1] << signal.start
        buffer = bytearray(word.to_bytes(8, "little"))
    counter = buffer[1] & 0x0F
    if counter <= 14:
        e2e_protect(buffer, message.frame_id, counter)
    if patch is None:
        encoded = message.encode({**raw, "crc": buffer[0]}, scaling=False, strict=False)
        assert encoded == bytes(buffer)
    return bytes(buffer)


@pytest.mark.parametrize("cob_id", sorted(E2E_COB_IDS), ids=hex)
@given(data=st.data())
def test_the_codec_decodes_what_cantools_encodes_over_the_dbc_ranges(
    cob_id: int, data: st.DataObject
) -> None:
    message = DB.get_message_by_frame_id(cob_id)
    raw = data.draw(_raw_signals(message))
    encoded = _with_crc(message, raw)
    frame = decode(cob_id, encoded)
    for name, value in raw.items():
        if name != "crc":
            assert _wire_value(frame, encoded, name) == value, name


def _limits() -> list[tuple[int, str, int]]:
    """For every DBC signal whose range does not fill its bits: the raw values just outside."""
    cases = []
    for message in E2E_MESSAGES:
        for signal in message.signals:
            if signal.name in ("crc", "data_id_nibble"):
                continue
            lo, hi = _raw_range(signal)
            choices = {int(k) for k in (signal.choices or {})}
            for outside in (lo - 1, hi + 1):
                if 0 <= outside < 1 << signal.length and outside not in choices:
                    cases.append((message.frame_id, signal.name, outside))
    return cases


@pytest.mark.parametrize(("cob_id", "signal", "value"), _limits())
def test_dbc_ranges_are_the_codec_ranges(cob_id: int, signal: str, value: int) -> None:
    message = DB.get_message_by_frame_id(cob_id)
    mux = message.get_signal_by_name(signal).multiplexer_ids
    raw = {s.name: _raw_range(s)[0] for s in message.signals if not s.multiplexer_ids}
    raw["data_id_nibble"] = (cob_id >> 8) & 0x0F
    if mux:
        raw["command"] = mux[0]
    with pytest.raises(DecodeError) as caught:
        decode(cob_id, _with_crc(message, raw, patch=(signal, value)))
    assert caught.value.field in {signal, WIRE_NAMES.get(signal), "argument"}
    assert caught.value.value == value


def test_dbc_file_is_loadable_by_plain_cantools() -> None:
    db = cantools.database.load_file(str(DBC))
    assert len(db.messages) == len(E2E_COB_IDS) + len(CIA_301_FRAMES)


def test_dbc_names_every_cia_301_frame_of_the_bus() -> None:
    others = {m.frame_id: m.name for m in DB.messages if m.frame_id not in E2E_COB_IDS}
    assert others == CIA_301_FRAMES
    for message in DB.messages:
        assert not message.is_extended_frame
        assert len({s.name for s in message.signals}) == len(message.signals)


@pytest.mark.parametrize("command", list(NmtCommand), ids=lambda c: c.name)
@pytest.mark.parametrize("node_id", [0, 0x01, 0x21, 0x22, 0x30, 0x7F], ids=hex)
def test_cantools_decodes_the_codecs_nmt(command: NmtCommand, node_id: int) -> None:
    frame = Nmt(command, node_id)
    decoded = DB.decode_message(frame.cob_id, frame.encode())
    assert str(decoded["command"]) == command.name and decoded["node_id"] == node_id


@pytest.mark.parametrize("state", list(NmtState), ids=lambda s: s.name)
@pytest.mark.parametrize("node_id", [0x01, 0x21, 0x22, 0x30], ids=hex)
def test_cantools_decodes_the_codecs_heartbeat(state: NmtState, node_id: int) -> None:
    frame = Heartbeat(node_id, state)
    decoded = DB.decode_message(frame.cob_id, frame.encode(), decode_choices=False)
    assert decoded == {"state": int(state), "reserved": 0}


@given(
    node_id=st.sampled_from(ALL_DEVICE_NODES),
    error_code=st.integers(0, 0xFFFF),
    error_register=st.integers(0, 0xFF),
    manufacturer=st.binary(min_size=5, max_size=5),
)
def test_cantools_decodes_the_codecs_emcy(
    node_id: int, error_code: int, error_register: int, manufacturer: bytes
) -> None:
    frame = Emcy(node_id, error_code, error_register, manufacturer)
    decoded = DB.decode_message(frame.cob_id, frame.encode())
    assert decoded == {
        "error_code": error_code,
        "error_register": error_register,
        "manufacturer": int.from_bytes(manufacturer, "little"),
    }


@pytest.mark.parametrize("node_id", [0x21, 0x22, 0x30], ids=hex)
def test_cantools_decodes_an_sdo_upload_request_and_its_response(node_id: int) -> None:
    request = bytes([0x40, 0x01, 0x20, 0x00, 0, 0, 0, 0])  # upload 0x2001 sub 0
    response = bytes([0x43, 0x01, 0x20, 0x00]) + (20_000).to_bytes(4, "little")
    assert DB.decode_message(0x600 + node_id, request) == {
        "ccs": 0x40,
        "index": 0x2001,
        "subindex": 0,
        "data": 0,
    }
    assert DB.decode_message(0x580 + node_id, response) == {
        "scs": 0x43,
        "index": 0x2001,
        "subindex": 0,
        "data": 20_000,
    }


# --- the EDS files ---------------------------------------------------------------------------

PUMP_DEFAULTS = {  # PROTOCOL.md 4.4: index -> (propofol, remifentanil)
    0x2000: (1, 2),
    0x2001: (20_000, 50),
    0x2002: (500, 500),
    0x2003: (1_200_000, 1_200_000),
    0x2004: (3000, 3000),
    0x2005: (0, 0),
    0x2006: (60, 60),
}


ALL_NODES = [*PUMP_NODE_IDS, NODE_BIS_MONITOR]


def _od(node_id: int) -> canopen.ObjectDictionary:
    if node_id == NODE_BIS_MONITOR:
        return bis_monitor_object_dictionary()
    return pump_object_dictionary(node_id)


@pytest.mark.parametrize("path", [SYRINGE_PUMP_EDS, BIS_MONITOR_EDS], ids=lambda p: p.name)
def test_eds_loads_in_canopen_as_local_and_remote_node(path: Any) -> None:
    node_id = NODE_BIS_MONITOR if path == BIS_MONITOR_EDS else PUMP_NODE_IDS[1]
    network = canopen.Network()
    local = canopen.LocalNode(node_id, str(path))
    remote = canopen.RemoteNode(node_id, str(path))
    network.add_node(remote)
    assert local.sdo[0x1017].raw == 1000
    assert remote.object_dictionary[0x1200][1].default == 0x600 + node_id
    assert remote.object_dictionary[0x1014].default == 0x80 + node_id


@pytest.mark.parametrize("node_id", ALL_NODES, ids=hex)
def test_cia_301_mandatory_entries_and_consumer_heartbeat(node_id: int) -> None:
    od = _od(node_id)
    assert od[0x1000].default == 0
    assert od[0x1001].default == 0
    assert od[0x1017].default == 1000
    assert [od[0x1018][i].default for i in range(5)] == [
        4,
        0,
        1 if node_id < 0x30 else 2,
        0x10000,
        0,
    ]
    assert od[0x1016][1].default == 0x0001_0BB8


@pytest.mark.parametrize("node_id", PUMP_NODE_IDS, ids=hex)
def test_pump_objects_have_the_protocol_defaults(node_id: int) -> None:
    od = pump_object_dictionary(node_id)
    which = PUMP_NODE_IDS.index(node_id)
    assert {index: od[index].default for index in PUMP_DEFAULTS} == {
        index: values[which] for index, values in PUMP_DEFAULTS.items()
    }
    assert od[0x2002].data_type == canopen.objectdictionary.UNSIGNED16
    assert od[0x2001].data_type == canopen.objectdictionary.UNSIGNED32
    assert od[0x2000].data_type == canopen.objectdictionary.UNSIGNED8


#: every object protocols.descriptions names (OD_*): its ParameterName and DataType in the EDS
NAMED_OBJECTS = {
    "OD_ERROR_REGISTER": ("Error register", canopen.objectdictionary.UNSIGNED8),
    "OD_CONSUMER_HEARTBEAT": ("Consumer heartbeat time 1", canopen.objectdictionary.UNSIGNED32),
    "OD_DRUG_CODE": ("Drug code", canopen.objectdictionary.UNSIGNED8),
    "OD_CONCENTRATION_UG_ML": ("Concentration", canopen.objectdictionary.UNSIGNED32),
    "OD_SYRINGE_VOLUME": ("Syringe volume", canopen.objectdictionary.UNSIGNED16),
    "OD_MAX_RATE": ("Maximum rate", canopen.objectdictionary.UNSIGNED32),
    "OD_CMD_TIMEOUT": ("Command timeout", canopen.objectdictionary.UNSIGNED16),
    "OD_FALLBACK": ("Fallback policy", canopen.objectdictionary.UNSIGNED8),
    "OD_HOLD_MAX": ("Hold maximum", canopen.objectdictionary.UNSIGNED16),
}


def test_the_named_objects_are_those_of_the_eds() -> None:
    named = {k: v for k, v in vars(descriptions).items() if k.startswith("OD_")}
    assert set(named) == set(NAMED_OBJECTS)
    od = canopen.import_od(str(SYRINGE_PUMP_EDS), PUMP_NODE_IDS[0])
    for name, (index, subindex) in named.items():
        entry = od[index][subindex] if subindex else od[index]
        assert isinstance(entry, canopen.objectdictionary.ODVariable), name
        assert (entry.index, entry.subindex) == (index, subindex), name
        assert (entry.name, entry.data_type) == NAMED_OBJECTS[name], name


def test_pump_od_refuses_a_non_pump_node() -> None:
    with pytest.raises(ValueError, match="node_id: 0x30 is not a pump"):
        pump_object_dictionary(NODE_BIS_MONITOR)


def _pdo_maps(node_id: int, od: Any) -> list[Any]:
    node = canopen.RemoteNode(node_id, od)
    canopen.Network().add_node(node)
    node.tpdo.read(from_od=True)
    node.rpdo.read(from_od=True)
    return [m for m in [*node.tpdo.map.values(), *node.rpdo.map.values()] if m.enabled]


@pytest.mark.parametrize("node_id", ALL_NODES, ids=hex)
def test_pdo_mappings_reproduce_the_dbc_layouts(node_id: int) -> None:
    maps = _pdo_maps(node_id, _od(node_id))
    expected = {
        m.frame_id
        for m in E2E_MESSAGES
        if m.senders[0] != "Emulator" and m.frame_id & 0x7F == node_id
    }
    assert {m.cob_id for m in maps} == expected
    for pdo in maps:
        assert pdo.trans_type == 0xFF
        message = DB.get_message_by_frame_id(pdo.cob_id)
        mapped = [(v.name.split(".")[1], v.offset, v.length) for v in pdo.map]
        assert sum(length for _, _, length in mapped) == 64
        assert message.name.startswith(pdo.map[0].name.split(".")[0])  # PUMP_STATUS_PROPOFOL
        dbc = {}
        for s in message.signals:
            name = "argument" if s.multiplexer_ids else s.name
            dbc.setdefault(name, set()).add((s.start, s.length))
        assert {name: {(offset, length)} for name, offset, length in mapped} == dbc
        for var in pdo.map:  # canopen's phys (EDS Factor) is the DBC's physical value
            name = var.name.split(".")[1]
            scales = {
                s.scale
                for s in message.signals
                if (bool(s.multiplexer_ids) if name == "argument" else s.name == name)
            }
            assert scales == {var.od.factor}, name
        if pdo.cob_id & 0x780 != 0x200:  # TPDOs every 1 s
            assert pdo.event_timer == 1000


PDO_FRAMES = st.one_of(
    *(v for k, v in E2E_FRAME_STRATEGIES.items() if k not in ("SIM_CLOCK", "SIM_ACK"))
)


@given(PDO_FRAMES)
def test_canopen_pdos_decode_and_encode_what_the_codec_does(frame: Any) -> None:
    cob_id = frame.cob_id
    node_id = cob_id & 0x7F
    (pdo,) = [m for m in _pdo_maps(node_id, _od(node_id)) if m.cob_id == cob_id]
    encoded = frame.encode()
    pdo.on_message(cob_id, encoded, 0.0)  # canopen's receive path
    for var in pdo.map:
        name = var.name.split(".")[1]
        expected = frame.argument if name == "argument" else _wire_value(frame, encoded, name)
        assert var.raw == expected, name
    pdo.data = bytearray(8)  # canopen's transmit path, field by field
    for var in pdo.map:
        name = var.name.split(".")[1]
        var.raw = frame.argument if name == "argument" else _wire_value(frame, encoded, name)
    assert bytes(pdo.data) == encoded
