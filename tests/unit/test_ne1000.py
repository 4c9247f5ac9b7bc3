"""NE-1000 safe-mode dialect: reference vectors, transcripts, nesp-lib as peer, number format,
rate quantisation, and the incremental parser under noise."""

from __future__ import annotations

import itertools
from decimal import Decimal

import nesp_lib
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from protocols import ne1000
from protocols.ne1000 import (
    AlarmCode,
    ClearDispensed,
    Diameter,
    Direction,
    Dispensed,
    DispensedData,
    ErrorCode,
    Ne1000CommandError,
    Ne1000Error,
    Ne1000Parser,
    Ne1000PumpParser,
    Ne1000Status,
    PumpDirection,
    Rate,
    RateData,
    RateUnit,
    Received,
    Reply,
    Run,
    SafeMode,
    Status,
    Stop,
    Version,
    VersionData,
    Volume,
    VolumeData,
    VolumeUnit,
)
from protocols.serial_framing import BadChecksumError, BadFrameError
from tests.unit._serial_streams import run_chunked, streams


def reference_crc(data: bytes) -> int:
    """Bitwise CRC-16/XMODEM, written from the catalogue definition (independent of binascii)."""
    crc = 0
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else crc << 1
            crc &= 0xFFFF
    return crc


def h(text: str) -> bytes:
    return bytes.fromhex(text)


# --------------------------------------------------------------------------------------------
# Reference vectors and framing


def test_crc_catalogue_check_value() -> None:
    assert reference_crc(b"123456789") == 0x31C3
    assert ne1000.crc16_xmodem(b"123456789") == 0x31C3


def test_reference_vector_run() -> None:
    frame = h("02 08 30 52 55 4e 44 07 03")
    assert Run(0).encode() == frame
    assert ne1000.decode_frame(frame) == b"0RUN"
    assert ne1000.decode_command(b"0RUN") == Run(0)


def test_reference_vector_saf10() -> None:
    frame = h("02 0a 30 53 41 46 31 30 63 be 03")
    assert SafeMode(0, 10).encode() == frame
    assert ne1000.decode_command(ne1000.decode_frame(frame)) == SafeMode(0, 10)


def test_length_counts_all_bytes_after_stx_and_crc_covers_payload_only() -> None:
    # From the vectors: 0x08 = 1 (length) + 4 ("0RUN") + 2 (CRC) + 1 (ETX); CRC over "0RUN".
    for frame, payload in [
        (h("02 08 30 52 55 4e 44 07 03"), b"0RUN"),
        (h("02 0a 30 53 41 46 31 30 63 be 03"), b"0SAF10"),
    ]:
        assert frame[1] == len(frame) - 1 == len(payload) + 4
        assert int.from_bytes(frame[-3:-1], "big") == reference_crc(payload)


def test_decode_frame_rejects_bad_crc_etx_length() -> None:
    good = bytearray(h("02 08 30 52 55 4e 44 07 03"))
    bad_crc = bytearray(good)
    bad_crc[-2] ^= 1
    with pytest.raises(BadChecksumError, match=r"received 0x4406, computed 0x4407"):
        ne1000.decode_frame(bytes(bad_crc))
    no_etx = bytearray(good)
    no_etx[-1] = 0x04
    with pytest.raises(BadFrameError, match=r"not ETX"):
        ne1000.decode_frame(bytes(no_etx))
    with pytest.raises(BadFrameError, match=r"length"):
        ne1000.decode_frame(bytes(good[:-1]))


def test_encode_frame_refuses_bad_payloads() -> None:
    with pytest.raises(ValueError, match=r"payload: 252 bytes exceed the maximum 251"):
        ne1000.encode_frame(b"0" * 252)
    with pytest.raises(ValueError, match=r"byte 0x0d is not printable"):
        ne1000.encode_frame(b"0RUN\r")
    assert ne1000.encode_frame(b"") == h("02 04 00 00 03")  # no address, no command


def test_manual_vector_saf0_without_address() -> None:
    # NE-1000 user manual, "RS-232 Protocol: Basic Mode": (0x2)(0x8) SAF0 (0x55)(0x43)(0x3).
    frame = h("02 08 53 41 46 30 55 43 03")
    assert reference_crc(b"SAF0") == 0x5543
    assert SafeMode(None, 0).encode() == frame
    assert ne1000.decode_command(ne1000.decode_frame(frame)) == SafeMode(None, 0)
    assert Status(None).encode() == h("02 04 00 00 03")
    assert ne1000.decode_command(b"") == Status(None)
    assert ne1000.decode_command(b"RUN") == Run(None)


def test_address_limits() -> None:
    assert Run(99).text() == "99RUN"
    with pytest.raises(ValueError, match=r"address: 100 outside 0..99"):
        Run(100)
    with pytest.raises(ValueError, match=r"address: -1 outside 0..99"):
        Reply(-1, Ne1000Status.STOPPED)


# --------------------------------------------------------------------------------------------
# Transcripts: command bytes -> reply bytes, hand-written from the dialect definition (CRCs from
# the bitwise reference above, checked against the PROTOCOL.md vectors).

TRANSCRIPT = [
    # (command value, command frame, reply value, reply frame)
    (Status(0), "02 05 30 36 53 03", Reply(0, Ne1000Status.STOPPED), "02 07 30 30 53 aa a6 03"),
    (
        Version(0),
        "02 08 30 56 45 52 48 09 03",
        Reply(0, Ne1000Status.STOPPED, "NE1000V3.928"),
        "02 13 30 30 53 4e 45 31 30 30 30 56 33 2e 39 32 38 27 22 03",
    ),
    (
        SafeMode(0, 10),
        "02 0a 30 53 41 46 31 30 63 be 03",
        Reply(0, Ne1000Status.STOPPED),
        "02 07 30 30 53 aa a6 03",
    ),
    (
        SafeMode(0),
        "02 08 30 53 41 46 3d 88 03",
        Reply(0, Ne1000Status.STOPPED, "10"),
        "02 09 30 30 53 31 30 27 6e 03",
    ),
    (
        Diameter(0, Decimal("26.59")),
        "02 0d 30 44 49 41 32 36 2e 35 39 57 ef 03",
        Reply(0, Ne1000Status.STOPPED),
        "02 07 30 30 53 aa a6 03",
    ),
    (
        Diameter(0),
        "02 08 30 44 49 41 02 35 03",
        Reply(0, Ne1000Status.STOPPED, "26.59"),
        "02 0c 30 30 53 32 36 2e 35 39 22 e5 03",
    ),
    (
        Direction(0, PumpDirection.INFUSE),
        "02 0b 30 44 49 52 49 4e 46 91 86 03",
        Reply(0, Ne1000Status.STOPPED),
        "02 07 30 30 53 aa a6 03",
    ),
    (
        Direction(0),
        "02 08 30 44 49 52 20 67 03",
        Reply(0, Ne1000Status.STOPPED, "INF"),
        "02 0a 30 30 53 49 4e 46 48 78 03",
    ),
    (
        Rate(0, Decimal("12.5"), RateUnit.ML_H),
        "02 0e 30 52 41 54 31 32 2e 35 4d 48 d6 d5 03",
        Reply(0, Ne1000Status.STOPPED),
        "02 07 30 30 53 aa a6 03",
    ),
    (
        Rate(0),
        "02 08 30 52 41 54 38 cb 03",
        Reply(0, Ne1000Status.STOPPED, "12.50MH"),
        "02 0e 30 30 53 31 32 2e 35 30 4d 48 3f e1 03",
    ),
    (
        Rate(0, Decimal("9999"), RateUnit.ML_MIN),
        "02 0e 30 52 41 54 39 39 39 39 4d 4d 58 26 03",
        Reply(0, Ne1000Status.STOPPED, error=ErrorCode.OUT_OF_RANGE),
        "02 0b 30 30 53 3f 4f 4f 52 23 3f 03",
    ),
    (
        Volume(0, unit=VolumeUnit.ML),
        "02 0a 30 56 4f 4c 4d 4c d7 5d 03",
        Reply(0, Ne1000Status.STOPPED),
        "02 07 30 30 53 aa a6 03",
    ),
    (
        Volume(0, Decimal("5")),
        "02 09 30 56 4f 4c 35 41 87 03",
        Reply(0, Ne1000Status.STOPPED),
        "02 07 30 30 53 aa a6 03",
    ),
    (
        Volume(0),
        "02 08 30 56 4f 4c 54 3d 03",
        Reply(0, Ne1000Status.STOPPED, "5.000ML"),
        "02 0e 30 30 53 35 2e 30 30 30 4d 4c d8 73 03",
    ),
    (
        Dispensed(0),
        "02 08 30 44 49 53 30 46 03",
        Reply(0, Ne1000Status.STOPPED, "I1.234W0.000ML"),
        "02 15 30 30 53 49 31 2e 32 33 34 57 30 2e 30 30 30 4d 4c a7 ea 03",
    ),
    (
        ClearDispensed(0, PumpDirection.INFUSE),
        "02 0b 30 43 4c 44 49 4e 46 46 ae 03",
        Reply(0, Ne1000Status.STOPPED),
        "02 07 30 30 53 aa a6 03",
    ),
    (
        Run(0),
        "02 08 30 52 55 4e 44 07 03",
        Reply(0, Ne1000Status.INFUSING),
        "02 07 30 30 49 19 dd 03",
    ),
    (
        Run(0),
        "02 08 30 52 55 4e 44 07 03",
        Reply(0, Ne1000Status.INFUSING, error=ErrorCode.NOT_APPLICABLE),
        "02 0a 30 30 49 3f 4e 41 21 3b 03",
    ),
    (
        Run(12),
        "02 09 31 32 52 55 4e 0f d0 03",
        Reply(12, Ne1000Status.INFUSING),
        "02 07 31 32 49 48 8f 03",
    ),
    (
        Stop(0),
        "02 08 30 53 54 50 b3 f9 03",
        Reply(0, Ne1000Status.STOPPED),
        "02 07 30 30 53 aa a6 03",
    ),
    (
        Status(0),
        "02 05 30 36 53 03",
        Reply(0, Ne1000Status.ALARM, alarm=AlarmCode.SAFE_MODE_TIMEOUT),
        "02 09 30 30 41 3f 54 05 40 03",
    ),
    (
        Status(0),
        "02 05 30 36 53 03",
        Reply(0, Ne1000Status.ALARM, alarm=AlarmCode.RESET),
        "02 09 30 30 41 3f 52 65 86 03",
    ),
    (
        Stop(0),
        "02 08 30 53 54 50 b3 f9 03",
        Reply(0, Ne1000Status.STOPPED, error=ErrorCode.IGNORED),
        "02 0b 30 30 53 3f 49 47 4e cb 8b 03",
    ),
]


@pytest.mark.parametrize(
    ("command", "command_hex", "reply", "reply_hex"),
    TRANSCRIPT,
    ids=[f"{i}-{c.text()}-{r.text()}" for i, (c, _, r, _) in enumerate(TRANSCRIPT)],
)
def test_transcript(
    command: ne1000.Command, command_hex: str, reply: Reply, reply_hex: str
) -> None:
    assert command.encode() == h(command_hex)
    assert ne1000.decode_command(ne1000.decode_frame(h(command_hex))) == command
    assert reply.encode() == h(reply_hex)
    assert ne1000.decode_reply(ne1000.decode_frame(h(reply_hex))) == reply
    # Through the incremental parser, byte by byte, both directions in one stream.
    parser = Ne1000Parser()
    payloads = [p for b in h(command_hex + reply_hex) for p in parser.feed(bytes([b]))]
    assert payloads == [command.text().encode(), reply.text().encode()]


def test_unknown_command_and_bad_arguments_name_the_reply_error() -> None:
    cases = [
        (b"0XYZ", ErrorCode.SYNTAX, "'XYZ' is not a supported command"),
        (b"0DIRUP", ErrorCode.SYNTAX, "argument 'UP' is not INF, WDR or REV"),
        (b"0RAT12.5XX", ErrorCode.SYNTAX, "unit 'XX' is not MM, MH, UM or UH"),
        (b"0RAT12345MH", ErrorCode.OUT_OF_RANGE, "more than the maximum 4 digits"),
        (b"0RAT0MH", ErrorCode.OUT_OF_RANGE, "below the minimum 0.001"),
        (b"0SAF256", ErrorCode.OUT_OF_RANGE, "timeout_s: 256 exceeds the maximum 255 s"),
        (b"0DIA1.2345", ErrorCode.OUT_OF_RANGE, "more than the maximum 4 digits"),
        (b"123RUN", ErrorCode.SYNTAX, "no known command name"),
        (b"*ADR", ErrorCode.SYNTAX, "'\\*ADR' has no known command name"),
        (b"0RUNX", ErrorCode.SYNTAX, "unexpected argument 'X'"),
        (b"0CLDREV", ErrorCode.SYNTAX, "not INF or WDR"),
    ]
    for payload, code, message in cases:
        with pytest.raises(Ne1000CommandError, match=message) as info:
            ne1000.decode_command(payload)
        assert info.value.reply_error is code, payload
    # An error reply for the syntax case is the bare "?" (hand-written frame above).
    assert Reply(0, Ne1000Status.STOPPED, error=ErrorCode.SYNTAX).encode() == h(
        "02 08 30 30 53 3f 75 1c 03"
    )


def test_decode_reply_rejects_malformed() -> None:
    for payload, message in [
        (b"0S", "not <2-digit address>"),
        (b"00Q", "not <2-digit address>"),
        (b"00A?Z", "not A\\? and one of R S T E O"),
        (b"00A", "not A\\? and one of"),
        (b"00S?XYZ", "is not \\?, \\?NA"),
    ]:
        with pytest.raises(Ne1000Error, match=message):
            ne1000.decode_reply(payload)


def test_reply_value_invariants() -> None:
    with pytest.raises(ValueError, match=r"ALARM needs an alarm code"):
        Reply(0, Ne1000Status.ALARM)
    with pytest.raises(ValueError, match=r"ALARM needs an alarm code"):
        Reply(0, Ne1000Status.STOPPED, alarm=AlarmCode.STALLED)
    with pytest.raises(ValueError, match=r"error reply"):
        Reply(0, Ne1000Status.STOPPED, "x", error=ErrorCode.IGNORED)
    with pytest.raises(ValueError, match=r"use error"):
        Reply(0, Ne1000Status.STOPPED, "?OOR")


def test_reply_data_types() -> None:
    assert RateData.parse("12.50MH") == RateData(Decimal("12.50"), RateUnit.ML_H)
    assert RateData.parse("12.50MH").rate_ul_h == 12500
    assert RateData.from_rate_ul_h(12500).text() == "12.50MH"
    assert VolumeData.parse("5.000ML").volume_ul == 5000
    assert VolumeData(Decimal("250.0"), VolumeUnit.UL).text() == "250.0UL"
    # no volume target (VOL 0, the power-on default) reads back as zero in the pump's form
    assert VolumeData(Decimal(0), VolumeUnit.ML).text() == "0.000ML"
    assert VolumeData.parse("0.000ML") == VolumeData(Decimal(0), VolumeUnit.ML)
    dispensed = DispensedData.parse("I1.234W0.000ML")
    assert (dispensed.infused_ul, dispensed.withdrawn_ul) == (1234, 0)
    assert dispensed.text() == "I1.234W0.000ML"
    assert VersionData.parse("NE1000V3.928") == VersionData(1000, 3, 928)
    assert VersionData(1000, 3, 928).text() == "NE1000V3.928"
    with pytest.raises(Ne1000Error, match=r"does not end in MM, MH, UM or UH"):
        RateData.parse("12.50ML")
    with pytest.raises(Ne1000Error, match=r"not I<n>W<n><ML|UL>"):
        DispensedData.parse("1.234ML")


def test_vol_0_clears_the_volume_target() -> None:
    # the NE-1000 runs without a volume target after VOL 0; below the 0.001 grid minimum of
    # other numbers, zero is still a value a driver must be able to send
    command = Volume(3, Decimal(0))
    assert command.text() == "3VOL0"
    assert ne1000.decode_command(ne1000.decode_frame(command.encode())) == command
    assert ne1000.decode_command(b"3VOL0.000") == command
    with pytest.raises(ValueError, match=r"volume value: 0.0001 is below the minimum 0.001"):
        Volume(3, Decimal("0.0001"))


def test_command_value_invariants() -> None:
    with pytest.raises(ValueError, match=r"rate unit: MH given without a value"):
        Rate(0, unit=RateUnit.ML_H)
    with pytest.raises(ValueError, match=r"rate value: 12.345 has more than 4 digits"):
        Rate(0, Decimal("12.345"), RateUnit.ML_H)
    with pytest.raises(ValueError, match=r"send one per command"):
        Volume(0, Decimal("5"), VolumeUnit.ML)
    with pytest.raises(ValueError, match=r"timeout_s: 256 outside 0..255 s"):
        SafeMode(0, 256)
    with pytest.raises(ValueError, match=r"not REV"):
        ClearDispensed(0, PumpDirection.REVERSE)
    with pytest.raises(ValueError, match=r"^direction: 'UP' is not one of 'INF', 'WDR', 'REV'$"):
        Direction(0, "UP")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"^unit: 'ML' is not one of 'MM', 'MH', 'UM', 'UH'$"):
        Rate(0, Decimal("1"), "ML")  # type: ignore[arg-type]
    assert Rate(0, Decimal("1"), "MH").unit is RateUnit.ML_H  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"^status: 'Q' is not one of"):
        Reply(0, "Q")  # type: ignore[arg-type]
    assert Reply(0, "A", alarm="T") == Reply(  # type: ignore[arg-type]
        0, Ne1000Status.ALARM, alarm=AlarmCode.SAFE_MODE_TIMEOUT
    )
    with pytest.raises(ValueError, match="data: 'é' is not printable ASCII"):
        Reply(0, Ne1000Status.STOPPED, "é")
    with pytest.raises(TypeError, match=r"timeout_s: 1\.5 is not an int"):
        SafeMode(0, 1.5)  # type: ignore[arg-type]
    assert Rate(0, Decimal("12.5")).text() == "0RAT12.5"  # unit kept by the pump
    assert ne1000.decode_command(b"0RAT12.5") == Rate(0, Decimal("12.5"))
    assert ne1000.decode_command(b"05RUN") == Run(5)  # leading zero accepted


# --------------------------------------------------------------------------------------------
# Numbers and rates


@pytest.mark.parametrize(
    ("value", "expected", "reply_text", "command_text"),
    [
        (Decimal("0.001"), Decimal("0.001"), "0.001", "0.001"),
        (Decimal("0.0004"), None, None, None),
        (Decimal("0.0005"), Decimal("0.000"), None, None),  # half to even: below the minimum
        (Decimal("0.0015"), Decimal("0.002"), "0.002", "0.002"),
        (Decimal("0.5"), Decimal("0.500"), "0.500", "0.5"),
        (Decimal("9.9996"), Decimal("10.00"), "10.00", "10"),
        (Decimal("12.5"), Decimal("12.500"), "12.50", "12.5"),
        (Decimal("123.45"), Decimal("123.4"), "123.4", "123.4"),
        (Decimal("999.96"), Decimal("1000"), "1000.", "1000"),
        (Decimal("1200"), Decimal("1200"), "1200.", "1200"),
        (Decimal("9999.4"), Decimal("9999"), "9999.", "9999"),
        (Decimal("9999.5"), None, None, None),
    ],
)
def test_quantise_and_format(
    value: Decimal, expected: Decimal | None, reply_text: str | None, command_text: str | None
) -> None:
    if expected is None or expected < Decimal("0.001"):
        with pytest.raises(ValueError, match=r"the (minimum 0.001|maximum 9999)"):
            ne1000.quantise_number(value, "x")
        return
    q = ne1000.quantise_number(value, "x")
    assert q == expected
    assert ne1000.format_reply_number(q, "x") == reply_text
    assert ne1000.format_command_number(q, "x") == command_text
    assert ne1000.parse_number(reply_text, "x") == q
    assert ne1000.parse_number(command_text, "x") == q


def test_quantise_errors_name_field_limit_value() -> None:
    with pytest.raises(ValueError, match=r"^rate value: 10000 exceeds the maximum 9999"):
        ne1000.quantise_number(Decimal("10000"), "rate value")
    with pytest.raises(ValueError, match=r"^volume: 0.0001 is below the minimum 0.001"):
        ne1000.quantise_number(Decimal("0.0001"), "volume")


def test_parse_number_forms() -> None:
    assert ne1000.parse_number(".5", "x") == Decimal("0.5")
    assert ne1000.parse_number("1234.", "x") == Decimal("1234")
    for text in ["", ".", "12345", "1.2345", "1,5", "-1", "1e3"]:
        with pytest.raises(Ne1000Error, match=r"x: "):
            ne1000.parse_number(text, "x")


@pytest.mark.parametrize(
    ("rate_ul_h", "value", "unit"),
    [
        (1, Decimal("1"), RateUnit.UL_H),
        (9999, Decimal("9999"), RateUnit.UL_H),
        (10000, Decimal("10"), RateUnit.ML_H),  # MH 10.00 exact beats UM 166.7 (10002)
        (
            10001,
            Decimal("166.7"),
            RateUnit.UL_MIN,
        ),  # tie at error 1 (UM 10002, MH 10000): smaller unit
        (12500, Decimal("12.5"), RateUnit.ML_H),
        (60000, Decimal("1000"), RateUnit.UL_MIN),
        (600000, Decimal("600"), RateUnit.ML_H),
        (1000500, Decimal("16.68"), RateUnit.ML_MIN),  # MM err 300 beats MH 1000 (err 500)
        (1200000, Decimal("1200"), RateUnit.ML_H),
        (599940000, Decimal("9999"), RateUnit.ML_MIN),
    ],
)
def test_encode_rate_table(rate_ul_h: int, value: Decimal, unit: RateUnit) -> None:
    got_value, got_unit = ne1000.encode_rate(rate_ul_h)
    assert (got_value, got_unit) == (value, unit)
    assert Rate.from_rate_ul_h(3, rate_ul_h) == Rate(3, value, unit)


def test_encode_rate_limits() -> None:
    with pytest.raises(ValueError, match=r"^rate_ul_h: 0 is below the minimum 1 uL/h"):
        ne1000.encode_rate(0)
    with pytest.raises(
        ValueError, match=r"^rate_ul_h: 599940001 exceeds the maximum 599940000 uL/h"
    ):
        ne1000.encode_rate(599940001)
    with pytest.raises(TypeError, match=r"rate_ul_h"):
        ne1000.encode_rate(12.5)  # type: ignore[arg-type]
    with pytest.raises(TypeError, match=r"rate_ul_h"):
        ne1000.encode_rate(True)


@given(st.integers(ne1000.RATE_MIN_UL_H, ne1000.RATE_MAX_UL_H))
@settings(max_examples=400)
def test_rate_round_trip_quantisation(rate_ul_h: int) -> None:
    value, unit = ne1000.encode_rate(rate_ul_h)
    decoded = ne1000.decode_rate(value, unit)
    error = abs(decoded - rate_ul_h)
    if rate_ul_h <= 9999:
        assert error == 0
    assert error * 2000 <= rate_ul_h  # at most 0.05 %
    # The text survives the wire and gives the same rate back.
    command = ne1000.decode_command(Rate(0, value, unit).text().encode())
    assert isinstance(command, Rate) and command.unit is unit
    assert command.value is not None and ne1000.decode_rate(command.value, unit) == decoded
    reply = RateData.parse(RateData(value, unit).text())
    assert reply.rate_ul_h == decoded
    # No unit does better (brute force over all four).
    for other in RateUnit:
        try:
            q = ne1000.quantise_number(Decimal(rate_ul_h) / other.ul_h, "r")
        except ValueError:
            continue
        assert abs(q * other.ul_h - rate_ul_h) >= error


def test_rate_worst_case_regions() -> None:
    # Sweep the starts of each unit's coarser decades, where the resolution is worst.
    worst = max(
        abs(ne1000.decode_rate(*ne1000.encode_rate(r)) - r) / r
        for start in (10000, 59990, 599940, 999000, 1000000, 9999000, 59990000)
        for r in range(start, start + 1500)
    )
    assert worst <= Decimal(1) / 2000


# --------------------------------------------------------------------------------------------
# nesp-lib (third-party NE-1000 driver) as a peer against a scripted pump built on our codec.


class ScriptedPump:
    """A minimal pump on our codec, enough to answer nesp-lib (test scaffolding only)."""

    def __init__(self, address: int) -> None:
        self.address = address
        self.parser = Ne1000PumpParser()
        self.status = Ne1000Status.STOPPED
        self.pending_alarm: AlarmCode | None = AlarmCode.RESET  # power-on reset
        self.diameter_mm = Decimal("14.43")
        self.direction = PumpDirection.INFUSE
        self.rate = RateData(Decimal("1.000"), RateUnit.ML_H)
        self.volume = VolumeData(Decimal("1.000"), VolumeUnit.ML)
        self.dispensed = DispensedData(Decimal("1.234"), Decimal("0"), VolumeUnit.ML)
        self.commands: list[ne1000.Command] = []
        self.framed: list[bool] = []  # per command: came in a safe-mode frame
        self.safe = False  # power-on: basic mode

    def reply_bytes(self, data: bytes) -> bytes:
        replies: list[Reply] = []
        before = self.parser.counters.bad_checksum
        for received in self.parser.feed(data):
            if self.safe and not received.safe:
                continue  # safe mode ignores basic lines
            try:
                command = ne1000.decode_command(received.payload)
            except Ne1000CommandError as error:
                replies.append(Reply(self.address, self.status, error=error.reply_error))
                continue
            self.commands.append(command)
            self.framed.append(received.safe)
            if isinstance(command, SafeMode) and command.timeout_s is not None:
                self.safe = command.timeout_s > 0  # the reply already uses the new mode
            replies.append(self.answer(command))
        if self.parser.counters.bad_checksum > before:
            replies.append(Reply(self.address, self.status, error=ErrorCode.COMMUNICATION))
        return b"".join(r.encode() if self.safe else r.encode_basic() for r in replies)

    def answer(self, command: ne1000.Command) -> Reply:
        if self.pending_alarm is not None:
            alarm, self.pending_alarm = self.pending_alarm, None
            return Reply(self.address, Ne1000Status.ALARM, alarm=alarm)
        data = ""
        if isinstance(command, Version):
            data = VersionData(1000, 3, 928).text()
        elif isinstance(command, Diameter):
            if command.diameter_mm is None:
                data = ne1000.format_reply_number(self.diameter_mm, "diameter_mm")
            else:
                self.diameter_mm = command.diameter_mm
        elif isinstance(command, Direction):
            if command.direction is None:
                data = str(self.direction)
            else:
                self.direction = command.direction
        elif isinstance(command, Rate):
            if command.value is None:
                data = self.rate.text()
            else:
                unit = command.unit or self.rate.unit
                if ne1000.decode_rate(command.value, unit) > 1_200_000:
                    return Reply(self.address, self.status, error=ErrorCode.OUT_OF_RANGE)
                self.rate = RateData(ne1000.quantise_number(command.value, "rate"), unit)
        elif isinstance(command, Volume):
            if command.value is None and command.unit is None:
                data = self.volume.text()
            elif command.unit is not None:
                self.volume = VolumeData(self.volume.value, command.unit)
            else:
                assert command.value is not None
                value = ne1000.quantise_number(command.value, "volume")
                self.volume = VolumeData(value, self.volume.unit)
        elif isinstance(command, Dispensed):
            data = self.dispensed.text()
        elif isinstance(command, ClearDispensed):
            self.dispensed = DispensedData(
                Decimal("0"), self.dispensed.withdrawn, self.dispensed.unit
            )
        elif isinstance(command, Run):
            if self.status is Ne1000Status.INFUSING:
                return Reply(self.address, self.status, error=ErrorCode.NOT_APPLICABLE)
            self.status = Ne1000Status.INFUSING
        elif isinstance(command, Stop):
            self.status = Ne1000Status.STOPPED
        return Reply(self.address, self.status, data)


class FakePort(nesp_lib.Port):
    """nesp-lib Port whose far end is a ScriptedPump (no serial device)."""

    def __init__(self, pump: ScriptedPump) -> None:  # no super().__init__: no device to open
        self.pump = pump
        self.rx = bytearray()
        self.corrupt_next = False

    def _transmit(self, data: bytes) -> None:
        if self.corrupt_next:
            self.corrupt_next = False
            data = data[:-2] + bytes([data[-2] ^ 0x5A]) + data[-1:]
        self.rx += self.pump.reply_bytes(data)

    def _receive(self, data_length: int) -> bytes:
        assert len(self.rx) >= data_length, f"nesp-lib waits for {data_length} bytes: {self.rx!r}"
        out = bytes(self.rx[:data_length])
        del self.rx[:data_length]
        return out

    @property
    def _waiting_receive(self) -> int:
        return len(self.rx)

    def close(self) -> None:
        pass


def test_nesp_lib_peer_session() -> None:
    scripted = ScriptedPump(address=7)
    port = FakePort(scripted)
    pump = nesp_lib.Pump(port, address=7, safe_mode_timeout_s=255)
    try:
        # nesp-lib sends SAF255, sees the power-on alarm A?R, repeats it, then asks VER.
        assert scripted.commands == [SafeMode(7, 255), SafeMode(7, 255), Version(7)]
        assert (pump.model_number, pump.firmware_version) == (1000, (3, 928))

        pump.syringe_diameter_mm = 26.59
        assert scripted.commands[-1] == Diameter(7, Decimal("26.59"))
        assert pump.syringe_diameter_mm == pytest.approx(26.59)

        pump.pumping_direction = nesp_lib.PumpingDirection.WITHDRAW
        assert scripted.commands[-1] == Direction(7, PumpDirection.WITHDRAW)
        assert pump.pumping_direction is nesp_lib.PumpingDirection.WITHDRAW

        # 12.5 mL/h: nesp-lib picks uL/min and truncates to 5 characters: "208.3UM".
        pump.pumping_rate_ml_per_min = 12.5 / 60
        assert scripted.commands[-1] == Rate(7, Decimal("208.3"), RateUnit.UL_MIN)
        assert pump.pumping_rate_ml_per_min == pytest.approx(0.2083)
        # A rate we chose, read back by nesp-lib.
        scripted.rate = RateData.from_rate_ul_h(12500)
        assert pump.pumping_rate_ml_per_min == pytest.approx(12.5 / 60)
        scripted.rate = RateData.from_rate_ul_h(1_000_500)
        assert pump.pumping_rate_ml_per_min == pytest.approx(16.68)

        pump.pumping_volume_ml = 5.0  # nesp-lib sends volumes below 10 mL in uL
        assert scripted.commands[-2:] == [Volume(7, unit=VolumeUnit.UL), Volume(7, Decimal("5000"))]
        assert scripted.volume.text() == "5000.UL"
        assert pump.pumping_volume_ml == pytest.approx(5.0)
        pump.pumping_volume_ml = 20.0
        assert scripted.commands[-2:] == [Volume(7, unit=VolumeUnit.ML), Volume(7, Decimal("20"))]
        assert pump.pumping_volume_ml == pytest.approx(20.0)

        assert pump.volume_infused_ml == pytest.approx(1.234)
        assert pump.volume_withdrawn_ml == 0
        pump.volume_infused_clear()
        assert scripted.commands[-1] == ClearDispensed(7, PumpDirection.INFUSE)
        assert pump.volume_infused_ml == 0

        pump.run(wait_while_running=False)
        assert scripted.commands[-1] == Run(7)
        assert pump.status is nesp_lib.Status.INFUSING
        with pytest.raises(nesp_lib.StateException):  # ?NA
            pump.run(wait_while_running=False)
        pump.stop()
        assert scripted.commands[-2:] == [Stop(7), Status(7)]
        assert pump.status is nesp_lib.Status.STOPPED

        with pytest.raises(ValueError):  # ?OOR from the pump
            pump.pumping_rate_ml_per_min = 500.0
        assert scripted.commands[-1] == Rate(7, Decimal("500"), RateUnit.ML_MIN)

        scripted.pending_alarm = AlarmCode.SAFE_MODE_TIMEOUT
        with pytest.raises(nesp_lib.StatusAlarmException) as alarm:
            _ = pump.status
        assert alarm.value.alarm_status is nesp_lib.AlarmStatus.TIMEOUT

        port.corrupt_next = True  # one damaged command: our parser counts it, replies ?COM
        with pytest.raises(nesp_lib.ChecksumRequestException):
            _ = pump.status
        assert scripted.parser.counters.bad_checksum == 1
        assert pump.status is nesp_lib.Status.STOPPED
        assert scripted.parser.counters.frames_ok == len(scripted.commands) + 0
    finally:
        pump.safe_mode_timeout_s = 0  # stops nesp-lib's heartbeat thread (basic-mode reply)
    assert scripted.commands[-1] == SafeMode(7, 0)
    assert not scripted.safe


def test_nesp_lib_peer_basic_mode_then_safe_mode() -> None:
    scripted = ScriptedPump(address=2)
    port = FakePort(scripted)
    pump = nesp_lib.Pump(port, address=2)  # nesp-lib's default: safe mode off
    try:
        # SAF0 goes framed (reply in basic mode), then everything in basic mode.
        assert scripted.commands == [SafeMode(2, 0), SafeMode(2, 0), Version(2)]
        assert scripted.framed == [True, True, False]
        pump.pumping_rate_ml_per_min = 1.0  # nesp-lib: "2RAT1000UM\r"
        assert scripted.commands[-1] == Rate(2, Decimal("1000"), RateUnit.UL_MIN)
        assert scripted.framed[-1] is False
        assert pump.pumping_rate_ml_per_min == pytest.approx(1.0)  # "02S1000.UM" unframed
        pump.run(wait_while_running=False)
        assert pump.running
        pump.stop()
        assert pump.status is nesp_lib.Status.STOPPED

        pump.safe_mode_timeout_s = 30
        assert (scripted.commands[-1], scripted.framed[-1], scripted.safe) == (
            SafeMode(2, 30),
            True,
            True,
        )
        assert pump.status is nesp_lib.Status.STOPPED
        assert scripted.framed[-1] is True
        # In safe mode a basic line is ignored: no reply, no command.
        count = len(scripted.commands)
        assert scripted.reply_bytes(Run(2).encode_basic()) == b""
        assert len(scripted.commands) == count
    finally:
        pump.safe_mode_timeout_s = 0
    assert not scripted.safe


# --------------------------------------------------------------------------------------------
# Incremental parser


def test_parser_resyncs_on_crc_containing_stx() -> None:
    # "0DIA" has CRC 02 35: damage the ETX so the scanner must try the 0x02 inside the CRC.
    damaged = bytearray(h("02 08 30 44 49 41 02 35 03"))
    damaged[-1] = 0x00
    parser = Ne1000Parser()
    out = parser.feed(bytes(damaged) + Run(0).encode())
    assert out == [b"0RUN"]
    c = parser.counters
    assert (c.frames_ok, c.bad_frame, c.bad_checksum, c.resyncs) == (1, 2, 0, 1)
    assert c.discarded_bytes == len(damaged)


def test_parser_counts_bad_checksum_and_garbage() -> None:
    bad = bytearray(Run(0).encode())
    bad[3] ^= 0x01
    parser = Ne1000Parser()
    out = parser.feed(b"\xff\x00junk" + bytes(bad) + Stop(1).encode() + b"zz")
    assert out == [b"1STP"]
    c = parser.counters
    assert (c.frames_ok, c.bad_checksum, c.resyncs) == (1, 1, 2)
    assert c.discarded_bytes == 6 + len(bad) + 2
    assert parser.buffered_bytes == 0


def test_parser_damaged_length_resolved_by_next_frame_and_flush() -> None:
    # A damaged length byte (0xff) claims 256 bytes; the next frame's STX inside the claimed
    # payload rejects the candidate at once, so the frame after it is not delayed.
    parser = Ne1000Parser()
    assert parser.feed(b"\x02\xff0RU") == []
    assert parser.buffered_bytes == 5
    assert parser.feed(Run(0).encode()) == [b"0RUN"]
    assert (parser.counters.bad_frame, parser.counters.discarded_bytes) == (1, 5)
    # An incomplete frame at the end of the input: flush drops it and counts it.
    assert parser.feed(b"\x02\x080R") == []
    assert parser.buffered_bytes == 4
    assert parser.flush() == []
    c = parser.counters
    assert (c.truncated, c.frames_ok, c.discarded_bytes, parser.buffered_bytes) == (1, 1, 9, 0)


def _ne_frames() -> st.SearchStrategy[bytes]:
    text = st.text(alphabet=st.characters(min_codepoint=0x20, max_codepoint=0x7E), min_size=1)
    return text.map(lambda t: ne1000.encode_frame(t[:60].encode()))


@given(streams(_ne_frames(), bytes([ne1000.STX]), lambda frame: range(1, len(frame))))
@settings(max_examples=300, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
def test_parser_stream_property(stream) -> None:  # type: ignore[no-untyped-def]
    parser = Ne1000Parser()
    out = run_chunked(parser, stream)
    expected = [ne1000.decode_frame(f) for f in stream.valid_frames]
    assert out == expected  # every valid frame after the damage, nothing else
    c = parser.counters
    assert c.frames_ok == len(out)
    assert c.discarded_bytes + sum(len(p) + 5 for p in out) == len(stream.data)
    damaged = sum(1 for s in stream.segments if s.kind in ("corrupt", "truncated"))
    assert c.bad_checksum + c.bad_frame + c.truncated >= damaged
    # Chunking does not matter: one chunk and byte by byte give the same frames.
    whole = Ne1000Parser()
    assert whole.feed(stream.data) + whole.flush() == out
    single = Ne1000Parser()
    assert [p for b in stream.data for p in single.feed(bytes([b]))] + single.flush() == out
    assert whole.counters == parser.counters == single.counters


@given(st.binary(max_size=600), st.lists(st.integers(0, 600), max_size=10))
@settings(max_examples=200)
def test_parser_never_crashes_on_arbitrary_bytes(data: bytes, cuts: list[int]) -> None:
    parser = Ne1000Parser()
    edges = [0, *sorted(c for c in cuts if 0 < c < len(data)), len(data)]
    out = []
    for a, b in itertools.pairwise(edges):
        out += parser.feed(data[a:b])
        assert parser.buffered_bytes < parser.max_frame_bytes
    out += parser.flush()
    for payload in out:  # anything returned really has a valid frame around it in the input
        frame = ne1000.encode_frame(payload)
        assert frame in data
        assert int.from_bytes(frame[-3:-1], "big") == reference_crc(payload)
    c = parser.counters
    assert c.discarded_bytes + sum(len(p) + 5 for p in out) == len(data)


# --------------------------------------------------------------------------------------------
# Pump-side parser: safe-mode frames and basic lines


def test_basic_mode_encodings() -> None:
    assert Run(0).encode_basic() == b"0RUN\r"
    assert Rate(3, Decimal("12.5"), RateUnit.ML_H).encode_basic() == b"3RAT12.5MH\r"
    assert Reply(0, Ne1000Status.INFUSING).encode_basic() == h("02 30 30 49 03")


def test_pump_parser_mixed_framings() -> None:
    parser = Ne1000PumpParser()
    stream = b"\x00\xff" + b"0RUN\r" + Run(0).encode() + b"\n" + b"12 stp\r" + b"3RAT12.5"
    out = parser.feed(stream)
    assert out == [
        Received(b"0RUN", safe=False),
        Received(b"0RUN", safe=True),
        Received(b"12STP", safe=False),  # spaces stripped, upper case (manual, basic mode)
    ]
    assert parser.buffered_bytes == 8  # "3RAT12.5" waits for its CR
    assert parser.feed(b"MH\r") == [Received(b"3RAT12.5MH", safe=False)]
    assert parser.counters.discarded_bytes == 3
    # Control characters inside a line are stripped; an STX ends a line candidate and starts a
    # frame; a line without CR is truncated on flush.
    assert parser.feed(b"0RU\x07N\r") == [Received(b"0RUN", safe=False)]
    assert parser.feed(b"0RU" + Stop(0).encode()) == [Received(b"0STP", safe=True)]
    assert parser.counters.bad_frame == 3  # the "0RU", "RU" and "U" candidates
    assert parser.feed(b"5DIA") == []
    assert parser.flush() == []
    assert parser.counters.truncated == 4  # "5DIA", "DIA", "IA", "A"
    # 256 bytes without CR: rejected at once, and so is every later start in them.
    long_parser = Ne1000PumpParser()
    assert long_parser.feed(b"1" * 300) == []
    assert long_parser.counters.bad_frame == 300 - 255
    assert long_parser.buffered_bytes == 255


def _basic_lines() -> st.SearchStrategy[bytes]:
    text = st.text(alphabet=st.characters(min_codepoint=0x20, max_codepoint=0x7E), max_size=30)
    return st.tuples(st.integers(0, 99), text).map(lambda a: f"{a[0]}{a[1]}".encode() + b"\r")


def _received(segment: bytes) -> Received:
    if segment[0] == ne1000.STX:
        return Received(ne1000.decode_frame(segment), safe=True)
    kept = bytes(b for b in segment[:-1] if b not in b" " and 0x20 <= b <= 0x7E)
    return Received(kept.upper(), safe=False)


@given(
    streams(
        st.one_of(_ne_frames(), _basic_lines()),
        bytes([ne1000.STX, *range(0x20, 0x7F)]),
        lambda frame: range(1, len(frame)),
        damage_frames=_ne_frames(),
        separator=b"\r",
    )
)
@settings(max_examples=300, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
def test_pump_parser_stream_property(stream) -> None:  # type: ignore[no-untyped-def]
    parser = Ne1000PumpParser()
    out = run_chunked(parser, stream)
    expected = [_received(f) for f in stream.valid_frames]
    # Safe-mode frames: exactly the valid ones. Basic lines have no CRC: the printable remains
    # of a damaged frame form an extra line up to the next CR (the separator after the damage),
    # so the valid items must appear in order among the output.
    assert [r for r in out if r.safe] == [r for r in expected if r.safe]
    remaining = iter(out)
    assert all(any(r == e for r in remaining) for e in expected)
    whole = Ne1000PumpParser()
    assert whole.feed(stream.data) + whole.flush() == out
    single = Ne1000PumpParser()
    assert [p for b in stream.data for p in single.feed(bytes([b]))] + single.flush() == out
    assert whole.counters == parser.counters == single.counters
