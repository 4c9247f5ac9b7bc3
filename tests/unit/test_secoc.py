"""protocols.secoc, the secure profile's frames (PROTOCOL.md section 9): the vectors, the
freshness reconstruction, every refusal, and an independent check of a recorded session's MACs
with the ``cryptography`` package alone."""

from __future__ import annotations

import re
from pathlib import Path

import can
import pytest
from cryptography.hazmat.primitives.ciphers import algorithms
from cryptography.hazmat.primitives.cmac import CMAC

from protocols.descriptions import SECURE_DBC, load_dbc, load_secure_dbc, secure_dbc_text
from protocols.e2e_p11 import E2ECounter
from protocols.errors import EncodeError
from protocols.frames import Heartbeat, Nmt, NmtCommand, NmtState, PumpCmd
from protocols.secoc import (
    SECURED_LENGTH,
    SecOcKey,
    SecOcReceiver,
    SecOcSender,
    SecOcStatus,
    authentic_data,
    secure_frame,
)

KEY = bytes(range(16))
PROTOCOL = Path(__file__).resolve().parents[2] / "protocols" / "PROTOCOL.md"


def _hex(text: str) -> bytes:
    return bytes.fromhex(text.replace(" ", ""))


def _set_rate() -> bytes:
    return E2ECounter().stamp(PumpCmd.set_rate(0x21, 7, 12_500)).encode()


VECTORS = [
    # (cob_id, classic data, fv, secured frame): PROTOCOL.md 9.6
    (0x221, _set_rate(), 1, "48 21 03 07 d4 30 00 00 08 01 00 00 03 fb 1a 7d b3 74 e5 ac"),
    (0x221, _set_rate(), 2, "48 21 03 07 d4 30 00 00 08 02 00 00 36 29 21 32 2d 47 3c 61"),
    (0x221, _set_rate(), 1 << 24, "48 21 03 07 d4 30 00 00 08 00 00 00 76 27 55 24 88 b4 00 85"),
    (
        0x000,
        Nmt(NmtCommand.START, 0).encode(),
        1,
        "01 00 00 00 00 00 00 00 02 01 00 00 56 10 2c 13 5d f0 69 e7",
    ),
    (
        0x701,
        Heartbeat(0x01, NmtState.OPERATIONAL).encode(),
        5,
        "05 00 00 00 00 00 00 00 01 05 00 00 4c bc 08 ba 8c 59 4c a7",
    ),
]


@pytest.mark.parametrize(("cob_id", "data", "fv", "secured"), VECTORS)
def test_vectors(cob_id: int, data: bytes, fv: int, secured: str) -> None:
    assert secure_frame(SecOcKey(KEY), cob_id, data, fv) == _hex(secured)
    assert secured in " ".join(PROTOCOL.read_text().split())  # the spec shows the same bytes


@pytest.mark.parametrize(("cob_id", "data", "fv", "secured"), VECTORS)
def test_vectors_recomputed_with_cryptography_alone(
    cob_id: int, data: bytes, fv: int, secured: str
) -> None:
    frame = _hex(secured)
    cmac = CMAC(algorithms.AES(KEY))
    cmac.update(cob_id.to_bytes(2, "big") + data + fv.to_bytes(8, "big"))
    assert frame[12:] == cmac.finalize()[:8]
    assert frame[8] == len(data) and frame[: len(data)] == data


def test_the_wrong_key_fails() -> None:
    frame = secure_frame(SecOcKey(KEY), 0x221, _set_rate(), 1)
    verified = SecOcReceiver(SecOcKey(bytes(16))).verify(0x221, frame)
    assert verified.status is SecOcStatus.BAD_MAC and verified.data is None


def test_a_receiver_follows_its_sender_and_refuses_replays() -> None:
    key = SecOcKey(KEY)
    sender, receiver = SecOcSender(key), SecOcReceiver(key)
    frames = [sender.secure(0x221, bytes([i]) * 8) for i in range(5)]
    assert receiver.verify(0x221, frames[0]).status is SecOcStatus.ACCEPTED
    # frames 1 and 2 lost: frame 3 is accepted, its FV rebuilt
    accepted = receiver.verify(0x221, frames[3])
    assert accepted.status is SecOcStatus.ACCEPTED and accepted.fv == 4
    assert accepted.data == bytes([3]) * 8
    # an older frame, and the same frame again: replays, the state unmoved
    assert receiver.verify(0x221, frames[1]).status is SecOcStatus.REPLAYED
    assert receiver.verify(0x221, frames[3]).status is SecOcStatus.REPLAYED
    assert receiver.latest_fv(0x221) == 4
    assert receiver.verify(0x221, frames[4]).status is SecOcStatus.ACCEPTED
    # a frame of one COB-ID is no frame of another
    assert receiver.verify(0x222, frames[4]).status is SecOcStatus.BAD_MAC


def test_a_receiver_that_starts_late_and_a_wrap_of_the_24_bits() -> None:
    key = SecOcKey(KEY)
    receiver = SecOcReceiver(key)
    for fv in ((1 << 24) - 2, (1 << 24) - 1, 1 << 24, (1 << 24) + 1, (3 << 23) + 7):
        verified = receiver.verify(0x010, secure_frame(key, 0x010, bytes(8), fv))
        assert verified.status is SecOcStatus.ACCEPTED and verified.fv == fv
    # a loss of 2**24 frames or more is not followed (PROTOCOL.md 9.2): a new key is needed
    lost = secure_frame(key, 0x010, bytes(8), (3 << 23) + 8 + (1 << 24))
    assert receiver.verify(0x010, lost).status is SecOcStatus.BAD_MAC


@pytest.mark.parametrize(
    ("frame", "is_fd", "status"),
    [
        (_set_rate(), False, SecOcStatus.NOT_SECURED),  # a classic frame
        (bytes(SECURED_LENGTH), False, SecOcStatus.NOT_SECURED),  # 20 bytes, not FD
        (bytes(24), True, SecOcStatus.NOT_SECURED),  # another FD length
        (bytes(8) + bytes([9]) + bytes(11), True, SecOcStatus.MALFORMED),  # n > 8
        (bytes([1, 2, 0, 0, 0, 0, 0, 1, 2]) + bytes(11), True, SecOcStatus.MALFORMED),  # padding
        (bytes(8) + bytes([8]) + bytes(11), True, SecOcStatus.BAD_MAC),
    ],
)
def test_refusals(frame: bytes, is_fd: bool, status: SecOcStatus) -> None:
    receiver = SecOcReceiver(SecOcKey(KEY))
    assert receiver.verify(0x221, frame, is_fd).status is status
    assert receiver.latest_fv(0x221) == 0


def test_bad_inputs_name_the_field() -> None:
    with pytest.raises(ValueError, match="key: 15 bytes, must be 16"):
        SecOcKey(bytes(15))
    with pytest.raises(EncodeError, match=r"SECURED\.n: 9"):
        secure_frame(SecOcKey(KEY), 0x221, bytes(9), 1)
    with pytest.raises(EncodeError, match=r"SECURED\.fv: 0"):
        secure_frame(SecOcKey(KEY), 0x221, bytes(8), 0)


def test_authentic_data_reads_a_frame_without_the_key() -> None:
    frame = secure_frame(SecOcKey(KEY), 0x000, b"\x01\x00", 3)
    assert authentic_data(frame) == b"\x01\x00"
    assert authentic_data(frame[:19]) is None


def test_the_secure_dbc_is_made_from_the_classic_one() -> None:
    assert SECURE_DBC.read_text(encoding="utf-8") == secure_dbc_text()  # regenerate: see module
    classic, secure = load_dbc(), load_secure_dbc()
    assert {m.frame_id for m in classic.messages} == {m.frame_id for m in secure.messages}
    for m in secure.messages:
        assert m.is_fd and m.length == SECURED_LENGTH
        original = classic.get_message_by_frame_id(m.frame_id)
        for sig in original.signals:
            assert (
                m.get_signal_by_name(sig.name).start,
                m.get_signal_by_name(sig.name).length,
            ) == (
                sig.start,
                sig.length,
            )
    decoded = secure.decode_message(0x221, _hex(VECTORS[0][3]))
    assert decoded["rate_ul_h"] == 12_500 and decoded["secoc_fv24"] == 1
    assert decoded["secoc_n"] == 8


def test_a_recorded_session_verifies_with_cryptography_alone(tmp_path: Path) -> None:
    """A short secure session: every frame of its wire log is a 20-byte FD frame whose MAC the
    `cryptography` package recomputes from the session's key file, with FVs counted per COB-ID
    from 1 (the session's processes are the only senders), and its payloads are bus.log's."""
    from tiva_hil.session import SessionConfig, run_session

    out = tmp_path / "session"
    result = run_session(SessionConfig(out, controller="pid", minutes=0.5))
    assert result.ok, result.verdict
    key_file = out / "secoc.key"
    assert key_file.stat().st_mode & 0o777 == 0o600
    key = bytes.fromhex(key_file.read_text().strip())
    wire = list(can.LogReader(str(out / "bus_wire.log")))
    classic = list(can.LogReader(str(out / "bus.log")))
    assert len(wire) > 300 and len(wire) == len(classic)
    fv: dict[int, int] = {}
    for secured, plain in zip(wire, classic, strict=True):
        data = bytes(secured.data)
        assert secured.is_fd and len(data) == 20
        cob_id = secured.arbitration_id
        n = data[8]
        fv[cob_id] = fv.get(cob_id, 0) + 1
        assert int.from_bytes(data[9:12], "little") == fv[cob_id] & 0xFFFFFF
        cmac = CMAC(algorithms.AES(key))
        cmac.update(cob_id.to_bytes(2, "big") + data[:n] + fv[cob_id].to_bytes(8, "big"))
        assert data[12:] == cmac.finalize()[:8], (hex(cob_id), fv[cob_id])
        assert (plain.arbitration_id, bytes(plain.data)) == (cob_id, data[:n])
    assert not re.search(key.hex(), (out / "session.json").read_text())  # the key is not logged
