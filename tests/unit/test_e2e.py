"""E2E Profile 11 (PROTOCOL.md section 3): reference vectors, an independent CRC, error detection,
the sender counter and the receiver rules."""

from __future__ import annotations

import dataclasses

import pytest
from hypothesis import given
from hypothesis import strategies as st

from protocols.e2e_p11 import (
    E2ECounter,
    E2EReceiver,
    E2EStats,
    RxStatus,
    e2e_check,
    e2e_protect,
)
from protocols.errors import DecodeError
from protocols.frames import (
    BisFlags,
    BisProc1,
    BisProc2,
    BisProc3,
    ClockMode,
    PumpAlarm,
    PumpCmd,
    PumpCommand,
    PumpState,
    PumpStatus,
    PumpVolume,
    SimAck,
    SimClock,
    decode,
)
from tests.unit._protocol_frames import E2E_FRAME_STRATEGIES, counters, e2e_frames

VECTORS = [  # PROTOCOL.md section 3: (DataID, counter, bytes)
    (0x1B0, 1, "f4 11 d9 01 98 03 00 00"),
    (0x123, 1, "77 11 00 00 00 00 00 00"),
    (0x221, 1, "48 21 03 07 d4 30 00 00"),
    (0x221, 2, "bd 22 01 08 00 00 00 00"),
    (0x1A1, 1, "ba 11 01 00 d4 30 00 07"),
    (0x010, 1, "e0 01 d0 07 00 00 01 00"),
]


def reference_crc(data_id: int, data: bytes) -> int:
    """CRC of Profile 11 in DataID mode NIBBLE, written from the definition, bit by bit.

    CRC-8 SAE J1850 polynomial 0x1D, start value 0x00, no final XOR (Profile 11), over the
    DataID low byte, a zero byte (the high byte is carried as a nibble in byte 1 instead), then
    bytes 1..7 of the frame.
    """
    crc = 0x00
    for byte in bytes([data_id & 0xFF, 0x00]) + data[1:]:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc


#: one fixed example of each process frame type
EXAMPLES = [
    SimClock(2000, ClockMode.LOCKSTEP),
    SimAck(2000, 1),
    PumpCmd.set_rate(0x21, 7, 12_500),
    PumpStatus(0x22, PumpState.INFUSING, PumpAlarm.SILENCED, 0xABCDEF, 7),
    PumpVolume(0x21, 123_456, 321),
    BisProc1(473, 920, 0),
    BisProc2(3507, 1850, 6543),
    BisProc3(BisFlags.BIS_VALID, 3, 4700),
]


# --- the CRC ----------------------------------------------------------------------------------


@pytest.mark.parametrize(("data_id", "counter", "hex_"), VECTORS)
def test_reference_vector(data_id: int, counter: int, hex_: str) -> None:
    expected = bytes.fromhex(hex_)
    buffer = bytearray(2) + bytearray(expected[2:])
    e2e_protect(buffer, data_id, counter)
    assert bytes(buffer) == expected
    assert e2e_check(expected, data_id)
    assert reference_crc(data_id, expected) == expected[0]
    assert expected[1] == counter | ((data_id >> 8) & 0x0F) << 4


@given(st.integers(0, 0x7FF), counters, st.binary(min_size=6, max_size=6))
def test_library_crc_equals_the_definition(data_id: int, counter: int, payload: bytes) -> None:
    buffer = bytearray(2) + bytearray(payload)
    e2e_protect(buffer, data_id, counter)
    assert buffer[0] == reference_crc(data_id, bytes(buffer))
    assert buffer[1] == counter | ((data_id >> 8) & 0x0F) << 4


@given(e2e_frames)
def test_every_single_bit_flip_is_detected(frame: object) -> None:
    data = frame.encode()  # type: ignore[attr-defined]
    cob_id = frame.cob_id  # type: ignore[attr-defined]
    for bit in range(64):
        flipped = bytearray(data)
        flipped[bit // 8] ^= 1 << (bit % 8)
        assert not e2e_check(flipped, cob_id), f"bit {bit} of {data.hex(' ')}"
        with pytest.raises(DecodeError):
            decode(cob_id, bytes(flipped))
        assert E2EReceiver(cob_id).check(flipped) is RxStatus.CRC_ERROR


@pytest.mark.parametrize("frame", EXAMPLES, ids=lambda f: f.NAME)
def test_a_wrong_data_id_is_detected_for_every_other_cob_id(frame: object) -> None:
    data = frame.encode()  # type: ignore[attr-defined]
    own = frame.cob_id  # type: ignore[attr-defined]
    assert e2e_check(data, own)
    accepted = [cob for cob in range(0x800) if e2e_check(data, cob)]
    assert accepted == [own]


def test_every_frame_type_has_an_example() -> None:
    assert {type(f).NAME for f in EXAMPLES} == set(E2E_FRAME_STRATEGIES)


# --- the sender counter -----------------------------------------------------------------------


def test_sender_counter_starts_at_1_and_wraps_14_to_0() -> None:
    counter = E2ECounter()
    assert counter.value == 0
    assert [counter.next() for _ in range(17)] == [*range(1, 15), 0, 1, 2]


def test_stamp_sets_the_counter_and_keeps_the_rest() -> None:
    counter = E2ECounter()
    frame = PumpCmd(0x21, PumpCommand.KEEPALIVE, 3)
    stamped = [counter.stamp(frame) for _ in range(15)]
    assert [f.counter for f in stamped] == [*range(1, 15), 0]
    assert all(dataclasses.replace(f, counter=0) == frame for f in stamped)


# --- the receiver rules -----------------------------------------------------------------------

COB = 0x221


class Stream:
    """A sender of PUMP_CMD keepalives on COB 0x221 whose frames can be skipped or damaged."""

    def __init__(self) -> None:
        self.counter = E2ECounter()
        self.last = b""

    def next(self) -> bytes:
        self.last = self.counter.stamp(PumpCmd(0x21, PumpCommand.KEEPALIVE, 0)).encode()
        return self.last

    def skip(self, n: int) -> None:
        for _ in range(n):
            self.next()


def corrupt(data: bytes) -> bytes:
    return bytes([data[0] ^ 0x80]) + data[1:]


def test_first_frame_of_a_fresh_sender_is_accepted() -> None:
    rx, tx = E2EReceiver(COB), Stream()
    assert rx.check(tx.next()) is RxStatus.OK
    assert rx.in_sync
    assert rx.stats == E2EStats(accepted=1)


def test_counter_wrap_14_to_0_is_in_sequence() -> None:
    rx, tx = E2EReceiver(COB), Stream()
    statuses = [rx.check(tx.next()) for _ in range(40)]
    assert statuses == [RxStatus.OK] * 40
    assert rx.stats == E2EStats(accepted=40)


def test_repeat_is_ignored_and_is_not_a_drop() -> None:
    rx, tx = E2EReceiver(COB), Stream()
    first = tx.next()
    assert rx.check(first) is RxStatus.OK
    assert rx.check(corrupt(tx.next())) is RxStatus.CRC_ERROR  # counter 2 lost
    assert rx.consecutive_drops == 1
    assert rx.check(first) is RxStatus.REPEATED
    assert rx.check(first) is RxStatus.REPEATED
    assert not RxStatus.REPEATED.accepted and not RxStatus.REPEATED.dropped
    assert rx.consecutive_drops == 1
    assert rx.check(tx.next()) is RxStatus.OK_SOME_LOST  # counter 3 after 1
    assert rx.check(tx.last) is RxStatus.REPEATED
    assert rx.stats == E2EStats(accepted=2, lost=1, repeated=3, crc_errors=1)


def test_a_lost_first_frame_is_counted_as_lost() -> None:
    rx, tx = E2EReceiver(COB), Stream()
    assert rx.check(corrupt(tx.next())) is RxStatus.CRC_ERROR
    assert rx.check(tx.next()) is RxStatus.OK_SOME_LOST
    assert rx.stats == E2EStats(accepted=1, lost=1, crc_errors=1)


@pytest.mark.parametrize("lost", [1, 2])
def test_delta_2_and_3_are_accepted_and_count_the_lost_frames(lost: int) -> None:
    rx, tx = E2EReceiver(COB), Stream()
    rx.check(tx.next())
    tx.skip(lost)
    assert rx.check(tx.next()) is RxStatus.OK_SOME_LOST
    assert rx.in_sync
    assert rx.stats == E2EStats(accepted=2, lost=lost)


@pytest.mark.parametrize("start", [0, 5, 13, 14])
@pytest.mark.parametrize("skipped", range(3, 12))
def test_larger_jump_is_a_sequence_error_then_two_valid_frames_resync(
    start: int, skipped: int
) -> None:
    rx, tx = E2EReceiver(COB), Stream()
    for _ in range(1 + start):  # in sync, the last counter is start + 1
        assert rx.check(tx.next()) is RxStatus.OK
    tx.skip(skipped)  # delta = skipped + 1 = 4..14
    assert rx.check(tx.next()) is RxStatus.WRONG_SEQUENCE
    assert not rx.in_sync
    assert rx.check(tx.next()) is RxStatus.SYNCING  # first valid frame: dropped
    assert rx.check(tx.next()) is RxStatus.OK  # second consecutive valid frame: resync
    assert rx.in_sync
    assert rx.stats == E2EStats(accepted=start + 2, sequence_errors=1, sync_drops=1)


def test_resync_counts_only_consecutive_valid_frames() -> None:
    rx, tx = E2EReceiver(COB), Stream()
    rx.check(tx.next())
    tx.skip(5)
    assert rx.check(tx.next()) is RxStatus.WRONG_SEQUENCE
    assert rx.check(tx.next()) is RxStatus.SYNCING
    assert rx.check(corrupt(tx.next())) is RxStatus.CRC_ERROR  # breaks the run
    assert rx.check(tx.next()) is RxStatus.SYNCING  # delta 2 from the last good: valid, 1st
    assert rx.check(tx.last) is RxStatus.REPEATED  # neither counts nor breaks
    tx.skip(2)
    assert rx.check(tx.next()) is RxStatus.OK_SOME_LOST  # delta 3: valid, 2nd: resync
    assert rx.in_sync
    assert rx.stats == E2EStats(
        accepted=2, lost=2, repeated=1, crc_errors=1, sequence_errors=1, sync_drops=2
    )


def test_a_new_jump_while_out_of_sync_restarts_from_that_frame() -> None:
    rx, tx = E2EReceiver(COB), Stream()
    rx.check(tx.next())  # 1
    tx.skip(5)
    assert rx.check(tx.next()) is RxStatus.WRONG_SEQUENCE  # 7: candidate
    assert rx.check(tx.next()) is RxStatus.SYNCING  # 8
    tx.skip(5)
    assert rx.check(tx.next()) is RxStatus.WRONG_SEQUENCE  # 14: fits neither stream
    assert rx.check(tx.next()) is RxStatus.SYNCING  # 0
    assert rx.check(tx.next()) is RxStatus.REPEATED  # 1: the reference's own counter
    assert rx.check(tx.next()) is RxStatus.OK  # 2: continues the accepted stream
    assert rx.stats.sequence_errors == 2


def test_one_unexpected_frame_does_not_desynchronise_the_true_sender() -> None:
    """A single frame with a valid CRC and a counter jump (a stray or foreign frame) is
    dropped; the sender's next frame is accepted, so no drop run builds up (protocols/
    PROTOCOL.md section 3, receiver rules of v1.1; vector: counters 1, 2, 9, 3, 4)."""
    rx, tx = E2EReceiver(COB), Stream()
    assert rx.check(tx.next()) is RxStatus.OK  # 1
    assert rx.check(tx.next()) is RxStatus.OK  # 2
    stray = Stream()
    stray.skip(8)
    assert rx.check(stray.next()) is RxStatus.WRONG_SEQUENCE  # 9, a foreign frame
    assert rx.consecutive_drops == 1 and not rx.in_sync
    assert rx.check(tx.next()) is RxStatus.OK  # 3
    assert rx.consecutive_drops == 0 and rx.in_sync
    assert rx.check(tx.next()) is RxStatus.OK  # 4
    assert rx.stats == E2EStats(accepted=4, sequence_errors=1)


def test_a_foreign_stream_out_of_the_window_never_makes_a_drop_run() -> None:
    """A second sender on the same COB-ID, its counters 7 ahead, interleaved frame by frame:
    every true frame is accepted, so the pump's comm-fault (3 drops in a row) never fires.
    (A foreign stream inside the window is indistinguishable without authentication.)"""
    rx, tx, stray = E2EReceiver(COB), Stream(), Stream()
    stray.skip(7)
    for _ in range(30):
        assert rx.check(tx.next()).accepted
        assert rx.check(stray.next()).dropped
        assert rx.consecutive_drops == 1


def test_a_restarted_sender_resynchronises_after_two_frames() -> None:
    """Vector: counters 1, 2, then a sender restarted at 9: 9, 10, 11 ->
    OK, OK, WRONG_SEQUENCE, SYNCING, OK."""
    rx, tx = E2EReceiver(COB), Stream()
    statuses = [rx.check(tx.next()) for _ in range(2)]
    restarted = Stream()
    restarted.skip(8)
    statuses += [rx.check(restarted.next()) for _ in range(3)]
    assert statuses == [
        RxStatus.OK,
        RxStatus.OK,
        RxStatus.WRONG_SEQUENCE,
        RxStatus.SYNCING,
        RxStatus.OK,
    ]
    assert rx.check(tx.next()) is RxStatus.WRONG_SEQUENCE  # the old stream is gone now


def test_consecutive_drops_count_crc_length_sequence_and_sync_drops() -> None:
    rx, tx = E2EReceiver(COB), Stream()
    assert rx.check(tx.next()) is RxStatus.OK
    assert rx.check(corrupt(tx.next())) is RxStatus.CRC_ERROR
    assert rx.check(tx.next()[:7]) is RxStatus.LENGTH_ERROR
    assert rx.consecutive_drops == 2
    tx.skip(6)
    assert rx.check(tx.next()) is RxStatus.WRONG_SEQUENCE
    assert rx.consecutive_drops == 3  # the pump's comm-fault threshold
    assert rx.check(tx.next()) is RxStatus.SYNCING
    assert rx.consecutive_drops == 4
    assert rx.check(tx.next()).accepted
    assert rx.consecutive_drops == 0
    assert rx.stats == E2EStats(
        accepted=2, crc_errors=1, length_errors=1, sequence_errors=1, sync_drops=1
    )


def test_reset_returns_to_the_initial_state() -> None:
    rx, tx = E2EReceiver(COB), Stream()
    rx.check(tx.next())
    tx.skip(7)
    rx.check(tx.next())
    rx.reset()
    assert rx.in_sync and rx.stats == E2EStats()
    assert rx.check(Stream().next()) is RxStatus.OK


def test_a_frame_of_another_cob_id_is_a_crc_error() -> None:
    rx = E2EReceiver(0x222)
    assert rx.check(Stream().next()) is RxStatus.CRC_ERROR


@given(st.lists(st.integers(1, 3), min_size=1, max_size=60))
def test_any_gaps_up_to_two_frames_are_all_accepted(deltas: list[int]) -> None:
    rx, tx = E2EReceiver(COB), Stream()
    for delta in deltas:
        tx.skip(delta - 1)
        assert rx.check(tx.next()).accepted
    assert rx.stats == E2EStats(accepted=len(deltas), lost=sum(deltas) - len(deltas))


@given(
    st.lists(
        st.tuples(
            st.sampled_from(["send", "skip", "repeat", "corrupt", "truncate"]), st.integers(0, 9)
        ),
        max_size=80,
    )
)
def test_the_receiver_never_accepts_a_damaged_frame_and_its_counts_add_up(
    events: list[tuple[str, int]],
) -> None:
    rx, tx = E2EReceiver(COB), Stream()
    seen = 0
    for kind, n in events:
        if kind == "skip":
            tx.skip(n)
            continue
        data = tx.last if kind == "repeat" and tx.last else tx.next()
        if kind == "corrupt":
            data = bytearray(data)
            data[n % 8] ^= 1 << (n % 8)
        elif kind == "truncate":
            data = data[: n % 8]
        status = rx.check(bytes(data))
        seen += 1
        if kind in ("corrupt", "truncate"):
            assert status in (RxStatus.CRC_ERROR, RxStatus.LENGTH_ERROR)
        if status.accepted:
            assert rx.consecutive_drops == 0
    s = rx.stats
    total = s.accepted + s.repeated + s.crc_errors + s.length_errors + s.sequence_errors
    assert total + s.sync_drops == seen


def test_a_counter_of_15_is_dropped_as_a_crc_error() -> None:
    from e2e.p11 import E2E_P11_DATAID_NIBBLE, e2e_p11_protect

    frame = bytearray.fromhex("00 0f 00 00 00 00 00 00")
    e2e_p11_protect(frame, COB, data_id_mode=E2E_P11_DATAID_NIBBLE, increment_counter=False)
    assert frame[0] == reference_crc(COB, bytes(frame))  # the CRC itself is right
    rx = E2EReceiver(COB)
    assert rx.check(frame) is RxStatus.CRC_ERROR
    assert rx.in_sync and rx.consecutive_drops == 1


def _frame(counter: int) -> bytes:
    return PumpCmd(0x21, PumpCommand.KEEPALIVE, 0, counter=counter).encode()


@pytest.mark.parametrize(
    ("counters", "verdicts"),
    [  # the vectors of PROTOCOL.md section 3, receiver rules 1.1
        ((1, 2, 9, 3, 4), ("OK", "OK", "WRONG_SEQUENCE", "OK", "OK")),
        ((1, 2, 9, 10, 11), ("OK", "OK", "WRONG_SEQUENCE", "SYNCING", "OK")),
        ((1, 2, 9, 3, 10, 4), ("OK", "OK", "WRONG_SEQUENCE", "OK", "WRONG_SEQUENCE", "OK")),
    ],
)
def test_the_receiver_rule_vectors(counters: tuple[int, ...], verdicts: tuple[str, ...]) -> None:
    rx = E2EReceiver(COB)
    assert tuple(rx.check(_frame(c)).name for c in counters) == verdicts
