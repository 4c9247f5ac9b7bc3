"""Serial faces of the emulated devices: an NE-1000 pump and a BIS Vista monitor on ptys.

With these the whole serial chain runs on one machine: the emulator owns the device models
(:class:`patient_emulator.pump.SyringePump`, :class:`patient_emulator.monitor.BisMonitor`); a
face puts one of them behind a pseudo-terminal (``os.openpty``) and speaks the device's serial
dialect (``protocols.ne1000``, ``protocols.bis_vista``) on it. A driver, a gateway or a
third-party client opens :attr:`port_path` (the slave side) like a real serial port.

Time is an argument: the emulator calls ``step(t_s)`` with the simulation time; everything the
face does (replies, the safe-mode watchdog, the 0.5 s inter-byte timeout, the 1 s output period)
happens inside that call, at that time. :class:`RealTimeRunner` calls ``step`` from a thread on
a scaled monotonic clock for the command line and for tests; the emulator's own loop may call
``step`` instead. A face is not thread-safe: one caller at a time (the runner holds
:attr:`RealTimeRunner.lock` around each step; hold it to read the model from another thread).

NE-1000 face (:class:`Ne1000Face`)
----------------------------------
The rules a real pump follows, as the NE-1000 user manual gives them, and the choices made here
where the model needs one:

- Framing: safe-mode frames are accepted in either mode (third-party drivers send ``SAF``
  framed whatever the mode); in basic mode (``SAF0``) basic lines ``<payload>CR`` are accepted
  too and every reply is ``STX payload ETX``; in safe mode basic lines are ignored and replies
  are framed. The reply to ``SAF`` is in the mode it sets. A safe-mode frame that fails its CRC
  gets ``?COM`` (one per rejected frame, counted by the parser); other damaged bytes get no
  reply. An incomplete packet is discarded after 0.5 s of simulation time without a byte.
- Address: the pump answers commands without an address or with its own; others are for other
  pumps on the network and get no reply.
- Safe-mode watchdog (``SAF<n>``, n = 1..255 s): every valid packet restarts the timer, which
  runs from the first valid packet after power-on or after it fired. When it fires the pump
  stops (the model gets STOP at that exact time) and raises alarm ``T``.
- Alarms: a pending alarm is sent unprompted at once in safe mode (auto-alarm, which does not
  acknowledge it), and as the reply to the next valid command, which acknowledges it: that
  command is not executed. The pump powers up with the reset alarm ``R`` pending
  (``power_on_alarm``). A model in ALARM (occlusion, empty syringe) raises the stall alarm
  ``S``; acknowledging it sends CLEAR_ALARM to the model, and while the cause persists the
  alarm stays pending (not sent again unprompted): the next command reports it again.
- Status character: ``I`` while the model infuses (INFUSING or BOLUS), ``P`` after ``STP``
  stopped a running infusion (a second ``STP`` or a finished volume gives ``S``), else ``S``
  (our reading of the manual's paused/stopped program states, not checked on a real pump).
- RAT: the value and unit as sent (no unit: the current unit; changing the unit while pumping is
  ``?NA``, as the manual says); the model runs at the rate in uL/h rounded half to even to its
  1 uL/h resolution; a rate that rounds to 0 or exceeds the model's ``max_rate_ul_h`` is
  ``?OOR``. Rates take effect at once, also while pumping.
- VOL: a target volume ends the infusion exactly when reached (status ``S``); no target (the
  power-on default, or VOL 0) infuses until stopped. VOL ML / VOL UL set the volume unit of VOL
  and DIS replies (default from the diameter: UL up to 14.0 mm, ML above; our choice after the
  manual's automatic units, not checked on a real pump). DIS reports the model's
  infused volume (CLD INF resets it) on the 4-digit grid, in UL while it fits, else in ML.
- DIA: 0.1 .. 80 mm (the NE-1000's range); it does not change the model. DIA, DIR and VOL set
  while pumping are ``?NA``. The model cannot withdraw: ``DIR WDR`` (or ``REV``) is ``?NA``.
- The face keeps the model OPERATIONAL (it boots and starts it) and sends it a KEEPALIVE on
  every step: the CAN deadman of the model has no meaning behind a serial face, whose deadman
  is the safe-mode watchdog.

BIS Vista face (:class:`BisVistaFace`)
--------------------------------------
Sends one processed-variables message (0x34, with the extra variables) in a DATA packet each
time the monitor model has a sample due, from the BIS the caller gives; packet number and
message sequence count up from 0 and wrap. Bytes from the host are read and discarded (counted):
the face streams without being asked.

Fault injection (both faces): :meth:`_PtyFace.unplug` closes the pty (a pulled cable: the
driver's next read or write fails); :meth:`Ne1000Face.corrupt_rx` / :meth:`corrupt_tx` flip a
bit in a coming frame; :meth:`_PtyFace.inject_tx` writes raw bytes (noise) into the stream.
"""

from __future__ import annotations

import math
import os
import select
import threading
import time
import tty
from collections.abc import Callable
from dataclasses import dataclass, fields
from decimal import ROUND_HALF_EVEN, Decimal

from patient_emulator.monitor import BisMonitor, BisSample
from patient_emulator.pump import SyringePump
from protocols import bis_vista, ne1000
from protocols.frames import BisFlags, NmtCommand, NmtState, PumpCommand, PumpState
from protocols.ne1000 import (
    AlarmCode,
    ErrorCode,
    Ne1000Status,
    PumpDirection,
    RateUnit,
    Reply,
    VolumeUnit,
)
from protocols.serial_framing import ScannerCounters

__all__ = [
    "DIAMETER_MAX_MM",
    "DIAMETER_MIN_MM",
    "FIRMWARE",
    "BisVistaFace",
    "Ne1000Face",
    "Ne1000FaceCounters",
    "RealTimeRunner",
    "processed_variables_of",
]

DIAMETER_MIN_MM = Decimal("0.1")
DIAMETER_MAX_MM = Decimal("80")
#: Volume units follow the diameter at power-on: UL up to this diameter, ML above (mm).
UL_DIAMETER_MAX_MM = Decimal("14.0")
#: The VER reply of the emulated pump.
FIRMWARE = ne1000.VersionData(model=1000, major=3, minor=928)
_READ_BYTES = 4096


class _PtyFace:
    """A pty whose slave path a client opens; the face reads and writes the master side."""

    def __init__(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)
        os.set_blocking(master, False)
        self._master: int | None = master
        self._slave: int | None = slave  # kept open: the master stays usable between clients
        self._port_path = os.ttyname(slave)
        self.tx_dropped_bytes = 0

    @property
    def port_path(self) -> str:
        """The slave device path, e.g. ``/dev/pts/7``: what a driver opens."""
        return self._port_path

    @property
    def fileno(self) -> int | None:
        """The master file descriptor (for ``select``), None once unplugged."""
        return self._master

    @property
    def plugged(self) -> bool:
        return self._master is not None

    def unplug(self) -> None:
        """Close the pty (idempotent): the client's next read or write fails."""
        for fd in (self._master, self._slave):
            if fd is not None:
                os.close(fd)
        self._master = self._slave = None

    close = unplug

    def inject_tx(self, data: bytes) -> None:
        """Write raw bytes (noise) into the stream towards the client."""
        self._write(data)

    def _read(self) -> bytes:
        if self._master is None:
            return b""
        chunks = []
        while True:
            try:
                chunk = os.read(self._master, _READ_BYTES)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # EIO: no client has the slave open (cannot happen while we hold it)
                break
            if not chunk:
                break
            chunks.append(chunk)
        return b"".join(chunks)

    def _write(self, data: bytes) -> None:
        if self._master is None:
            self.tx_dropped_bytes += len(data)
            return
        try:
            written = os.write(self._master, data)
        except (BlockingIOError, InterruptedError):
            written = 0
        self.tx_dropped_bytes += len(data) - written  # a full pty buffer: nobody reads


# --------------------------------------------------------------------------------------------
# NE-1000


@dataclass(frozen=True)
class Ne1000FaceCounters:
    """What the emulated pump saw (counts since power-on).

    Attributes
    ----------
    commands : int
        Valid commands addressed to this pump (alarm acknowledgements included).
    replies : int
        Replies sent (prompted).
    auto_alarms : int
        Unprompted alarm packets (safe mode).
    com_errors : int
        ``?COM`` replies (safe-mode frames that failed their CRC).
    ignored_basic : int
        Basic lines ignored in safe mode.
    other_address : int
        Commands for another address (no reply).
    watchdog_timeouts : int
        Safe-mode timeouts (alarm T).
    """

    commands: int = 0
    replies: int = 0
    auto_alarms: int = 0
    com_errors: int = 0
    ignored_basic: int = 0
    other_address: int = 0
    watchdog_timeouts: int = 0


class Ne1000Face(_PtyFace):
    """An emulated NE-1000 syringe pump on a pty, backed by a :class:`SyringePump` model.

    Parameters
    ----------
    pump : SyringePump
        The model; the face boots it and puts it OPERATIONAL at ``t0_s`` if needed.
    t0_s : float
        Simulation time at power-on, s.
    address : int
        Network address 0..99.
    safe_mode_timeout_s : int
        The mode at power-on, as the pump stored it: 0 basic mode, 1..255 safe mode.
    diameter_mm : Decimal
        Syringe inside diameter at power-on, mm.
    rate_value, rate_unit :
        The stored rate at power-on (1.000 mL/h).
    power_on_alarm : bool
        Power up with the reset alarm R pending, as a real pump does.
    """

    def __init__(
        self,
        pump: SyringePump,
        t0_s: float = 0.0,
        *,
        address: int = 0,
        safe_mode_timeout_s: int = 0,
        diameter_mm: Decimal = Decimal("26.7"),
        rate_value: Decimal = Decimal("1"),
        rate_unit: RateUnit = RateUnit.ML_H,
        power_on_alarm: bool = True,
    ) -> None:
        ne1000.SafeMode(address, safe_mode_timeout_s)  # range checks, named errors
        ne1000.Diameter(address, diameter_mm)
        ne1000.Rate(address, rate_value, rate_unit)
        if not isinstance(pump, SyringePump):
            raise TypeError(f"pump: {pump!r} is not a SyringePump")
        rate_ul_h = self._model_rate_ul_h(rate_value, RateUnit(rate_unit))
        if not 1 <= rate_ul_h <= pump.config.max_rate_ul_h:
            raise ValueError(
                f"rate_value: {rate_value} {rate_unit} is {rate_ul_h} uL/h, outside the model's "
                f"1..{pump.config.max_rate_ul_h} uL/h"
            )
        super().__init__()
        self._pump = pump
        self._t_s = float(t0_s)
        self._address = address
        self._safe_timeout_s = safe_mode_timeout_s
        self._watchdog_deadline_s: float | None = None
        #: Simulation time of the last valid packet and of the last watchdog timeout, s.
        self.last_valid_packet_s: float | None = None
        self.watchdog_fired_s: float | None = None
        self._diameter_mm = diameter_mm
        self._direction = PumpDirection.INFUSE
        self._rate_value = rate_value
        self._rate_unit = RateUnit(rate_unit)
        self._volume_unit = VolumeUnit.UL if diameter_mm <= UL_DIAMETER_MAX_MM else VolumeUnit.ML
        self._target_ul: Decimal | None = None
        self._run_start_infused_ul = 0.0  # model infused volume when the current run began
        self._paused = False
        self._alarm: AlarmCode | None = None
        self._model_alarm_raised = False
        self._parser = ne1000.Ne1000PumpParser()
        self._bad_checksum_seen = 0
        self._last_rx_s = self._t_s
        self._corrupt_rx: list[int] = []  # byte offsets (from now on) to flip
        self._rx_count = 0
        self._corrupt_tx = 0
        self._seq = 0
        self._model_fed_s = self._t_s  # time of the last command given to the model
        self._counts = {f.name: 0 for f in fields(Ne1000FaceCounters)}
        if pump.nmt_state is NmtState.BOOTUP:
            pump.boot(self._t_s)
        if pump.nmt_state is not NmtState.OPERATIONAL:
            pump.nmt_command(self._t_s, NmtCommand.START)
        self._model(PumpCommand.SET_RATE, rate_ul_h)
        if power_on_alarm:
            self._raise_alarm(AlarmCode.RESET)

    # ---------------------------------------------------------------- read-only state

    @property
    def pump(self) -> SyringePump:
        return self._pump

    @property
    def safe_mode(self) -> bool:
        return self._safe_timeout_s > 0

    @property
    def safe_mode_timeout_s(self) -> int:
        return self._safe_timeout_s

    @property
    def pending_alarm(self) -> AlarmCode | None:
        return self._alarm

    @property
    def status_character(self) -> Ne1000Status:
        """What the next status reply carries (ALARM while an alarm is pending)."""
        if self._alarm is not None:
            return Ne1000Status.ALARM
        return self._prompt()

    @property
    def counters(self) -> Ne1000FaceCounters:
        return Ne1000FaceCounters(**self._counts)

    @property
    def parser_counters(self) -> ScannerCounters:
        return self._parser.counters

    # ---------------------------------------------------------------- fault injection

    def corrupt_rx(self, offset: int = 3) -> None:
        """Flip bit 0 of the received byte ``offset`` bytes from now (line noise towards the
        pump; offset 3 is the first command letter of an addressed safe-mode frame)."""
        self._corrupt_rx.append(self._rx_count + offset)

    def corrupt_tx(self, count: int = 1) -> None:
        """Flip bit 0 of the CRC's low byte in the next ``count`` safe-mode frames sent."""
        self._corrupt_tx += count

    # ---------------------------------------------------------------- the step

    def step(self, t_s: float) -> None:
        """Advance to ``t_s``: fire due events, answer what arrived, keep the model alive."""
        if not self.plugged:
            return
        if not math.isfinite(t_s) or t_s < self._t_s:
            raise ValueError(f"t_s: {t_s} is before the face's time {self._t_s} s")
        self._events_until(t_s)
        self._t_s = t_s
        self._model(PumpCommand.KEEPALIVE)  # the model at t_s: replies describe it now
        self._check_model_alarm()
        data = self._read()
        if data:
            self._last_rx_s = t_s
            self._handle(self._parser.feed(self._apply_rx_faults(data)))
        elif self._parser.buffered_bytes and t_s - self._last_rx_s >= ne1000.INTER_BYTE_TIMEOUT_S:
            self._handle(self._parser.flush())
        self._check_model_alarm()

    def _apply_rx_faults(self, data: bytes) -> bytes:
        start, self._rx_count = self._rx_count, self._rx_count + len(data)
        hits = [o for o in self._corrupt_rx if start <= o < self._rx_count]
        if not hits:
            return data
        buf = bytearray(data)
        for offset in hits:
            buf[offset - start] ^= 0x01
            self._corrupt_rx.remove(offset)
        return bytes(buf)

    def _events_until(self, t_s: float) -> None:
        """Volume target reached and watchdog timeout up to ``t_s``, in time order."""
        while True:
            t_volume = self._volume_done_s()
            t_watchdog = self._watchdog_deadline_s
            volume_first = t_watchdog is None or (t_volume is not None and t_volume <= t_watchdog)
            if t_volume is not None and t_volume <= t_s and volume_first:
                self._model(PumpCommand.STOP, t_s=t_volume)
                self._paused = False
                continue
            if t_watchdog is not None and t_watchdog <= t_s:
                self._watchdog_deadline_s = None  # restarts with the next valid packet
                self.watchdog_fired_s = t_watchdog
                self._counts["watchdog_timeouts"] += 1
                self._model(PumpCommand.STOP, t_s=t_watchdog)
                self._paused = False
                self._raise_alarm(AlarmCode.SAFE_MODE_TIMEOUT)
                continue
            return

    def _volume_done_s(self) -> float | None:
        if self._target_ul is None or not self._infusing():
            return None
        rate_ul_h = self._pump.rate_ul_h
        if rate_ul_h <= 0:
            return None
        left_ul = float(self._target_ul) - (self._pump.infused_ul - self._run_start_infused_ul)
        return self._pump.t_s + max(left_ul, 0.0) * 3600.0 / rate_ul_h

    def _check_model_alarm(self) -> None:
        in_alarm = self._pump.state is PumpState.ALARM
        if in_alarm and not self._model_alarm_raised:
            self._paused = False
            self._raise_alarm(AlarmCode.STALLED)
        self._model_alarm_raised = in_alarm

    def _raise_alarm(self, code: AlarmCode) -> None:
        self._alarm = code
        if self.safe_mode:
            self._counts["auto_alarms"] += 1
            self._send(Reply(self._address, Ne1000Status.ALARM, alarm=code))

    # ---------------------------------------------------------------- commands

    def _handle(self, received: list[ne1000.Received]) -> None:
        bad = self._parser.counters.bad_checksum
        for _ in range(bad - self._bad_checksum_seen):
            self._counts["com_errors"] += 1
            self._send(Reply(self._address, self._prompt(), error=ErrorCode.COMMUNICATION))
        self._bad_checksum_seen = bad
        for item in received:
            if self.safe_mode and not item.safe:
                self._counts["ignored_basic"] += 1
                continue
            self._handle_payload(item.payload)

    def _handle_payload(self, payload: bytes) -> None:
        try:
            command = ne1000.decode_command(payload)
        except ne1000.Ne1000CommandError as error:
            address = _leading_address(payload)
            if address is not None and address != self._address:
                self._counts["other_address"] += 1
                return
            self._counts["commands"] += 1
            self._restart_watchdog()
            self._reply(Reply(self._address, self._prompt(), error=error.reply_error))
            return
        if command.address is not None and command.address != self._address:
            self._counts["other_address"] += 1
            return
        self._counts["commands"] += 1
        self._restart_watchdog()
        if self._alarm is not None:
            code, self._alarm = self._alarm, None
            self._reply(Reply(self._address, Ne1000Status.ALARM, alarm=code))
            if code is AlarmCode.STALLED:
                self._model(PumpCommand.CLEAR_ALARM)
                if self._pump.state is PumpState.ALARM:  # the cause persists: still pending
                    self._alarm = code
            return
        result = self._execute(command)
        if isinstance(result, ErrorCode):
            self._reply(Reply(self._address, self._prompt(), error=result))
        else:
            self._reply(Reply(self._address, self._prompt(), data=result))

    def _restart_watchdog(self) -> None:
        self.last_valid_packet_s = self._t_s
        if self.safe_mode:
            self._watchdog_deadline_s = self._t_s + self._safe_timeout_s

    def _execute(self, command: ne1000.Command) -> str | ErrorCode:
        """Apply a command; the reply data, or the error code."""
        running = self._infusing()
        if isinstance(command, ne1000.Status):
            return ""
        if isinstance(command, ne1000.Version):
            return FIRMWARE.text()
        if isinstance(command, ne1000.SafeMode):
            if command.timeout_s is None:
                return str(self._safe_timeout_s)
            self._safe_timeout_s = command.timeout_s
            self._watchdog_deadline_s = None
            self._restart_watchdog()
            return ""
        if isinstance(command, ne1000.Diameter):
            if command.diameter_mm is None:
                return ne1000.format_reply_number(self._diameter_mm, "diameter_mm")
            if running:
                return ErrorCode.NOT_APPLICABLE
            if not DIAMETER_MIN_MM <= command.diameter_mm <= DIAMETER_MAX_MM:
                return ErrorCode.OUT_OF_RANGE
            self._diameter_mm = command.diameter_mm
            return ""
        if isinstance(command, ne1000.Direction):
            if command.direction is None:
                return str(self._direction)
            if command.direction is not PumpDirection.INFUSE:
                return ErrorCode.NOT_APPLICABLE  # the model cannot withdraw
            return ""
        if isinstance(command, ne1000.Rate):
            return self._rate(command)
        if isinstance(command, ne1000.Volume):
            if command.value is None and command.unit is None:
                return self._volume_text(self._target_ul or Decimal(0))
            if running:
                return ErrorCode.NOT_APPLICABLE
            if command.unit is not None:
                self._volume_unit = VolumeUnit(command.unit)
            else:
                assert command.value is not None
                volume_ul = ne1000.decode_volume(command.value, self._volume_unit)
                self._target_ul = volume_ul or None  # VOL 0: no target
            return ""
        if isinstance(command, ne1000.Dispensed):
            infused = Decimal(self._pump.infused_ul)
            return f"I{self._dis_number(infused)}W0.000{self._dis_unit(infused)}"
        if isinstance(command, ne1000.ClearDispensed):
            if command.direction is PumpDirection.INFUSE:
                self._model(PumpCommand.RESET_VOLUME)
                self._run_start_infused_ul = 0.0
            return ""
        if isinstance(command, ne1000.Run):
            if not running:
                if not self._paused:
                    self._run_start_infused_ul = self._pump.infused_ul
                self._model(PumpCommand.RUN)
                self._paused = False
            return ""
        if isinstance(command, ne1000.Stop):
            if running:
                self._model(PumpCommand.STOP)
                self._paused = True
            else:
                self._paused = False
            return ""
        raise AssertionError(f"unhandled command {command!r}")  # decode_command's types

    def _rate(self, command: ne1000.Rate) -> str | ErrorCode:
        if command.value is None:
            return ne1000.RateData(self._rate_value, self._rate_unit).text()
        unit = self._rate_unit if command.unit is None else RateUnit(command.unit)
        if self._infusing() and unit is not self._rate_unit:
            return ErrorCode.NOT_APPLICABLE  # units cannot change while pumping
        rate_ul_h = self._model_rate_ul_h(command.value, unit)
        if not 1 <= rate_ul_h <= self._pump.config.max_rate_ul_h:
            return ErrorCode.OUT_OF_RANGE
        self._rate_value, self._rate_unit = command.value, unit
        self._model(PumpCommand.SET_RATE, rate_ul_h)
        return ""

    @staticmethod
    def _model_rate_ul_h(value: Decimal, unit: RateUnit) -> int:
        exact = ne1000.decode_rate(value, unit)
        return int(exact.quantize(Decimal(1), rounding=ROUND_HALF_EVEN))

    def _volume_text(self, volume_ul: Decimal) -> str:
        unit = self._volume_unit
        value = ne1000.quantise_number(volume_ul / unit.ul, "volume") if volume_ul else volume_ul
        return ne1000.VolumeData(value, unit).text()

    def _dis_unit(self, infused_ul: Decimal) -> VolumeUnit:
        if self._volume_unit is VolumeUnit.UL and infused_ul < Decimal("9999.5"):
            return VolumeUnit.UL
        return VolumeUnit.ML

    def _dis_number(self, infused_ul: Decimal) -> str:
        unit = self._dis_unit(infused_ul)
        value = infused_ul / unit.ul
        if value < Decimal("0.0005"):
            return "0.000"
        return ne1000.format_reply_number(ne1000.quantise_number(value, "infused"), "infused")

    # ---------------------------------------------------------------- model and wire

    def _infusing(self) -> bool:
        return self._pump.state in (PumpState.INFUSING, PumpState.BOLUS)

    def _prompt(self) -> Ne1000Status:
        if self._infusing():
            return Ne1000Status.INFUSING
        return Ne1000Status.PAUSED if self._paused else Ne1000Status.STOPPED

    def _model(self, command: PumpCommand, argument: int = 0, *, t_s: float | None = None) -> None:
        """Send a command to the model at ``t_s`` (default the face's time), after KEEPALIVEs
        at most half the model's ``cmd_timeout`` apart since the previous command."""
        when = max(self._t_s if t_s is None else t_s, self._pump.t_s)
        period_s = self._pump.config.cmd_timeout_ms / 2000.0
        while when - self._model_fed_s > period_s:
            self._model_fed_s += period_s
            self._pump.handle_command(
                max(self._model_fed_s, self._pump.t_s), PumpCommand.KEEPALIVE, 0
            )
        self._model_fed_s = when
        self._seq = self._seq % 255 + 1
        self._pump.handle_command(when, command, self._seq, argument)

    def _reply(self, reply: Reply) -> None:
        self._counts["replies"] += 1
        self._send(reply)

    def _send(self, reply: Reply) -> None:
        if not self.safe_mode:
            self._write(reply.encode_basic())
            return
        frame = bytearray(reply.encode())
        if self._corrupt_tx:
            self._corrupt_tx -= 1
            frame[-2] ^= 0x01
        self._write(bytes(frame))


def _leading_address(payload: bytes) -> int | None:
    digits = b""
    for byte in payload[:2]:
        if not 0x30 <= byte <= 0x39:
            break
        digits += bytes([byte])
    return int(digits) if digits else None


# --------------------------------------------------------------------------------------------
# BIS Vista


def _tenths(value: float | None, per_unit: int) -> int | None:
    return None if value is None else round(value * per_unit)


def processed_variables_of(sample: BisSample) -> bis_vista.ProcessedVariables:
    """The processed-variables message content of a monitor sample (section 5 units)."""
    return bis_vista.ProcessedVariables(
        bis_tenths=_tenths(sample.bis, 10),
        sqi_permille=_tenths(sample.sqi_pct, 10),
        sr_permille=_tenths(sample.suppression_ratio_pct, 10),
        sef95_centihz=_tenths(sample.sef95_hz, 100),
        emg_centidb=_tenths(sample.emg_db, 100),
        total_power_centidb=_tenths(sample.total_power_db, 100),
        impedance_ohm=sample.impedance_ohm or 0,
        lead_off=bool(sample.flags & BisFlags.LEAD_OFF),
        artifact_bits=1 if sample.flags & BisFlags.ARTIFACT else 0,
        bursts_per_min=sample.burst_count_per_min,
    )


class BisVistaFace(_PtyFace):
    """An emulated BIS Vista monitor on a pty, backed by a :class:`BisMonitor` model.

    Parameters
    ----------
    monitor : BisMonitor
        The model; a message is sent whenever it has a sample due.
    """

    def __init__(self, monitor: BisMonitor) -> None:
        if not isinstance(monitor, BisMonitor):
            raise TypeError(f"monitor: {monitor!r} is not a BisMonitor")
        super().__init__()
        self._monitor = monitor
        self._number = 0
        self.sent = 0
        self.rx_discarded_bytes = 0
        self.last_sample: BisSample | None = None

    @property
    def monitor(self) -> BisMonitor:
        return self._monitor

    def step(self, t_s: float, bis: float) -> None:
        """At ``t_s``, with the patient's BIS ``bis``: send a message if a sample is due."""
        if not self.plugged:
            return
        self.rx_discarded_bytes += len(self._read())
        if not self._monitor.is_due(t_s):
            return
        sample = self._monitor.sample(t_s, bis)
        self.last_sample = sample
        message = processed_variables_of(sample).to_message(self._number)
        self._write(message.to_packet(self._number).encode())
        self._number = (self._number + 1) & 0xFFFF
        self.sent += 1


# --------------------------------------------------------------------------------------------
# Real time


class RealTimeRunner:
    """Call ``step(t_s)`` from a thread, ``t_s`` on a scaled monotonic clock.

    Parameters
    ----------
    step : callable
        Called with the simulation time in s, under :attr:`lock`.
    speed : float
        Simulation seconds per wall second (> 0).
    t0_s : float
        Simulation time at :meth:`start`.
    period_s : float
        Longest wall time between steps; a step also follows as soon as a watched file
        descriptor has input.
    fds : callable
        Returns the file descriptors to wait on (e.g. ``lambda: [face.fileno]``).

    A step that raises ends the thread; :attr:`error` holds the exception.
    """

    def __init__(
        self,
        step: Callable[[float], None],
        *,
        speed: float = 1.0,
        t0_s: float = 0.0,
        period_s: float = 0.005,
        fds: Callable[[], list[int | None]] = list,
    ) -> None:
        if not (math.isfinite(speed) and speed > 0):
            raise ValueError(f"speed: {speed!r} must be a finite number > 0")
        if not (math.isfinite(period_s) and period_s > 0):
            raise ValueError(f"period_s: {period_s!r} must be a finite number > 0 s")
        self._step = step
        self._speed = speed
        self._t0_s = t0_s
        self._period_s = period_s
        self._fds = fds
        self._start_wall_s: float | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.lock = threading.Lock()
        self.error: BaseException | None = None

    def now_s(self) -> float:
        """The simulation time now, s (``t0_s`` before :meth:`start`)."""
        if self._start_wall_s is None:
            return self._t0_s
        return self._t0_s + (time.monotonic() - self._start_wall_s) * self._speed

    def start(self) -> RealTimeRunner:
        self._start_wall_s = time.monotonic()
        self._thread = threading.Thread(target=self._run, name="serial-face", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the thread (idempotent)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join()

    def __enter__(self) -> RealTimeRunner:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                with self.lock:
                    self._step(self.now_s())
                fds = [fd for fd in self._fds() if fd is not None]
                if fds:
                    select.select(fds, [], [], self._period_s)
                else:
                    self._stop.wait(self._period_s)
        except BaseException as error:
            self.error = error
