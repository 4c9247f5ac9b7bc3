"""pyserial driver for the New Era NE-1000 syringe pump in safe mode (PROTOCOL.md section 7).

The wire format is :mod:`protocols.ne1000`; this module adds the port, time and failure handling:

- **Port**: any pyserial URL (``/dev/ttyUSB0``, ``loop://``, a pty path such as the one of
  :class:`bridge.processes.serial_faces.Ne1000Face`), 9600 8N1.
- **Start** (:meth:`Ne1000Driver.start`): ``SAF<n>`` in a safe-mode frame (the pump may be in
  basic mode, or have its power-on reset alarm pending: the first answer is then an unframed
  reply or the alarm, and the command is retried), then ``VER``, which must name an NE-1000.
- **One command, one reply**: before a command, bytes already received are read and handled
  (unprompted alarm packets become events). A command is sent up to ``1 + retries`` times: again
  after a reply timeout (no valid frame within ``reply_timeout_s``) and after ``?COM`` (the pump
  saw a bad CRC). Every command used here is idempotent, so a repeat is harmless. When every
  attempt fails, or the port fails (unplugged, closed), :class:`Ne1000CommError` is raised and
  :attr:`Ne1000Driver.comm_fault` is set; a later successful exchange clears it.
- **Replies**: ``?``, ``?NA``, ``?OOR`` and ``?IGN`` raise :class:`Ne1000RejectedError`
  naming the command and the code; an alarm reply (``A?R``, ``A?S``, ``A?T``...) raises
  :class:`Ne1000AlarmError` and records an :class:`Ne1000AlarmEvent`. The pump did not execute
  that command (the reply acknowledged the alarm); the caller decides what to do (e.g. the
  gateway reports the alarm and does not restart the pump on its own).
- **Safe-mode watchdog**: the pump stops and raises ``A?T`` when no valid packet arrives for the
  SAF timeout. :meth:`Ne1000Driver.keep_alive` (the gateway calls it each tick, with its
  monotonic time) sends a status query when ``keepalive_period_s`` (default a third of the SAF
  timeout) has passed since the last valid exchange; :meth:`Ne1000Driver.start_keepalive_thread`
  does the same from a thread. If the driver or its host dies, the pump stops by itself.
- **Comm-fault time**: a port failure is seen at the next exchange; a silent pump after
  ``(1 + retries) * reply_timeout_s``; with keep-alives, a fault is reported at the latest
  :attr:`Ne1000Driver.comm_fault_bound_s` after it happened.

Rates (:func:`quantise_rate_ul_h`)
----------------------------------
The manual forbids changing the rate units while pumping, so the driver sends every rate in one
unit, ``rate_unit`` (default mL/h, which spans 1 uL/h .. 9999 mL/h). The value is rounded half to
even to the 4-digit grid: in mL/h the realised rate is exact to 1 uL/h below 10 mL/h, and on a
grid of 10 uL/h below 100 mL/h, 100 uL/h below 1000 mL/h, 1000 uL/h from 1000 mL/h; the error is
at most half a step, at most 0.05 % of the rate above 10 mL/h. A rate of 0 cannot be sent (the
pump's minimum is one digit): stop the pump instead.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, fields
from decimal import Decimal
from typing import NoReturn, TypeVar

import serial

from bridge.serial_port import PORT_ERRORS, SerialDriver
from protocols import ne1000
from protocols.errors import TivaHilError
from protocols.ne1000 import (
    AlarmCode,
    ErrorCode,
    Ne1000Status,
    PumpDirection,
    RateUnit,
    Reply,
    VolumeUnit,
)

__all__ = [
    "Ne1000AlarmError",
    "Ne1000AlarmEvent",
    "Ne1000CommError",
    "Ne1000Driver",
    "Ne1000DriverCounters",
    "Ne1000DriverError",
    "Ne1000RejectedError",
    "quantise_rate_ul_h",
]

#: Status characters of a pump that is pumping.
RUNNING = frozenset({Ne1000Status.INFUSING, Ne1000Status.WITHDRAWING, Ne1000Status.PURGING})
_POLL_S = 0.01
_T = TypeVar("_T")


class Ne1000DriverError(TivaHilError):
    """Base class of the driver's errors."""


class Ne1000CommError(Ne1000DriverError, TimeoutError):
    """No valid reply after every attempt, or the port failed: the pump is out of reach."""


class Ne1000RejectedError(Ne1000DriverError, ValueError):
    """The pump answered a command with an error reply (``code``)."""

    def __init__(self, command: str, code: ErrorCode, status: Ne1000Status) -> None:
        self.command = command
        self.code = code
        self.status = status
        meaning = {
            ErrorCode.SYNTAX: "not recognised",
            ErrorCode.NOT_APPLICABLE: "not applicable now",
            ErrorCode.OUT_OF_RANGE: "out of range",
            ErrorCode.COMMUNICATION: "bad CRC at the pump",
            ErrorCode.IGNORED: "ignored (a new phase started)",
        }[code]
        super().__init__(f"command {command!r}: pump replied ?{code} ({meaning}), status {status}")


class Ne1000AlarmError(Ne1000DriverError):
    """The pump answered with an alarm; the command was not executed (alarm acknowledged)."""

    def __init__(self, command: str, alarm: AlarmCode) -> None:
        self.command = command
        self.alarm = alarm
        super().__init__(f"command {command!r}: pump in alarm A?{alarm} ({alarm.name})")


@dataclass(frozen=True)
class Ne1000AlarmEvent:
    """An alarm the pump reported.

    Attributes
    ----------
    t_s : float
        Driver clock time of reception, s.
    alarm : AlarmCode
        The alarm.
    solicited : bool
        True: the reply to a command (the pump acknowledged the alarm); False: an auto-alarm
        packet (the next command will get the alarm too).
    """

    t_s: float
    alarm: AlarmCode
    solicited: bool


@dataclass(frozen=True)
class Ne1000DriverCounters:
    """Counts since the driver was made.

    Attributes
    ----------
    commands : int
        Commands issued (each counted once, however many attempts).
    attempts : int
        Frames sent (commands plus retries).
    retries : int
        Re-sends after a timeout or ``?COM``.
    timeouts : int
        Attempts without a valid reply within ``reply_timeout_s``.
    com_errors : int
        ``?COM`` replies.
    bad_replies : int
        CRC-valid frames that are not a reply of this pump (bad text, other address).
    unsolicited : int
        Valid frames received outside an exchange (auto-alarms, late replies).
    alarms : int
        Alarm replies and packets.
    comm_faults : int
        :class:`Ne1000CommError` raised.
    bad_checksum, bad_frame, truncated, discarded_bytes : int
        The frame parser's counters (:class:`protocols.serial_framing.ScannerCounters`).
    """

    commands: int = 0
    attempts: int = 0
    retries: int = 0
    timeouts: int = 0
    com_errors: int = 0
    bad_replies: int = 0
    unsolicited: int = 0
    alarms: int = 0
    comm_faults: int = 0
    bad_checksum: int = 0
    bad_frame: int = 0
    truncated: int = 0
    discarded_bytes: int = 0


def quantise_rate_ul_h(rate_ul_h: int, unit: RateUnit = RateUnit.ML_H) -> tuple[Decimal, Decimal]:
    """The RAT value for a rate in a unit, and the rate the pump realises.

    Parameters
    ----------
    rate_ul_h : int
        Rate in uL/h, > 0.
    unit : RateUnit
        The unit to send it in.

    Returns
    -------
    (Decimal, Decimal)
        The value on the 4-digit grid (half to even) and the realised rate in uL/h.

    Raises
    ------
    ValueError
        If the rate is not an int, or not representable in that unit (below 0.001 or above 9999).
    """
    if isinstance(rate_ul_h, bool) or not isinstance(rate_ul_h, int):
        raise TypeError(f"rate_ul_h: {rate_ul_h!r} is not an int")
    if rate_ul_h < 1:
        raise ValueError(f"rate_ul_h: {rate_ul_h} is below the minimum 1 uL/h (stop instead)")
    value = ne1000.quantise_number(Decimal(rate_ul_h) / unit.ul_h, f"rate_ul_h in {unit}")
    return value, ne1000.decode_rate(value, unit)


class Ne1000Driver(SerialDriver):
    """An NE-1000 pump in safe mode on a pyserial port.

    Parameters
    ----------
    port : serial.SerialBase
        An open port (see :meth:`open`: 9600 8N1; call :meth:`start` next); its timeout is set
        to a short poll interval.
    address : int
        Pump address 0..99.
    safe_timeout_s : int
        SAF timeout, 1..255 s.
    reply_timeout_s : float
        Wall time to wait for each reply, s.
    retries : int
        Re-sends of a command after a timeout or ``?COM`` (bounded, >= 0).
    keepalive_period_s : float or None
        Status-query period of :meth:`keep_alive`; default ``safe_timeout_s / 3``. Must be below
        ``safe_timeout_s - (1 + retries) * reply_timeout_s`` so that a keep-alive, retries
        included, reaches the pump in time.
    rate_unit : RateUnit
        The unit of every RAT command (see the module docstring).
    clock : callable
        Monotonic time in s (event times, keep-alive schedule).
    """

    BAUD_RATE = ne1000.BAUD_RATE
    OPEN_TIMEOUT_S = _POLL_S
    COMM_ERROR = Ne1000CommError

    def __init__(
        self,
        port: serial.SerialBase,
        *,
        address: int = 0,
        safe_timeout_s: int = 5,
        reply_timeout_s: float = 0.5,
        retries: int = 2,
        keepalive_period_s: float | None = None,
        rate_unit: RateUnit = RateUnit.ML_H,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        ne1000.SafeMode(address, safe_timeout_s)  # address and timeout ranges, named errors
        if safe_timeout_s == 0:
            raise ValueError("safe_timeout_s: 0 is basic mode; the driver needs 1..255 s")
        if not reply_timeout_s > 0:
            raise ValueError(f"reply_timeout_s: {reply_timeout_s} must be > 0 s")
        if isinstance(retries, bool) or not isinstance(retries, int) or retries < 0:
            raise ValueError(f"retries: {retries!r} must be an int >= 0")
        period = safe_timeout_s / 3 if keepalive_period_s is None else keepalive_period_s
        limit = safe_timeout_s - (1 + retries) * reply_timeout_s
        if not 0 < period < limit:
            raise ValueError(
                f"keepalive_period_s: {period:g} must be in (0, {limit:g}) s: safe_timeout_s "
                f"{safe_timeout_s} minus (1 + retries) x reply_timeout_s"
            )
        self._port = port
        self._port.timeout = min(_POLL_S, reply_timeout_s)
        self._address = address
        self._safe_timeout_s = safe_timeout_s
        self._reply_timeout_s = reply_timeout_s
        self._retries = retries
        self._keepalive_period_s = period
        self._rate_unit = RateUnit(rate_unit)
        self._clock = clock
        self._parser = ne1000.Ne1000Parser()
        self._inbox: deque[Reply] = deque()
        self._lock = threading.RLock()
        self._counts = {f.name: 0 for f in fields(Ne1000DriverCounters)}
        self._events: list[Ne1000AlarmEvent] = []
        self._last_exchange_s: float | None = None
        self._last_status: Ne1000Status | None = None
        self._comm_fault = False
        self._keepalive_thread: threading.Thread | None = None
        self._keepalive_stop = threading.Event()
        self.keepalive_error: Ne1000DriverError | None = None

    # ---------------------------------------------------------------- state

    @property
    def counters(self) -> Ne1000DriverCounters:
        return self._counters(Ne1000DriverCounters, **self._counts)

    @property
    def comm_fault(self) -> bool:
        """True since the last :class:`Ne1000CommError`, until an exchange succeeds."""
        return self._comm_fault

    @property
    def last_status(self) -> Ne1000Status | None:
        """The status character of the last valid reply (ALARM for an alarm)."""
        return self._last_status

    @property
    def keepalive_period_s(self) -> float:
        return self._keepalive_period_s

    @property
    def comm_fault_bound_s(self) -> float:
        """Longest time from a failure to :class:`Ne1000CommError` while keep-alives run, s:
        one keep-alive period plus every attempt's reply timeout."""
        return self._keepalive_period_s + (1 + self._retries) * self._reply_timeout_s

    def take_events(self) -> list[Ne1000AlarmEvent]:
        """Alarm events since the last call, oldest first."""
        with self._lock:
            events, self._events = self._events, []
        return events

    # ---------------------------------------------------------------- commands

    def start(self) -> ne1000.VersionData:
        """Enter safe mode (SAF) and check the model (VER); returns the firmware version.

        A pending alarm (the power-on reset alarm) answers the first SAF and is recorded as an
        event; SAF is then sent again.

        Raises
        ------
        Ne1000DriverError
            If the pump does not take SAF, or is not an NE-1000.
        """
        command = ne1000.SafeMode(self._address, self._safe_timeout_s)
        try:
            self._command(command)
        except Ne1000AlarmError:
            self._command(command)
        version = ne1000.VersionData.parse(self._command(ne1000.Version(self._address)).data)
        if version.model != 1000:
            raise Ne1000DriverError(f"VER: model {version.model} is not an NE-1000 ({version})")
        return version

    def status(self) -> Ne1000Status:
        """Query the status character."""
        return self._command(ne1000.Status(self._address)).status

    def set_diameter(self, diameter_mm: Decimal) -> None:
        """DIA: syringe inside diameter in mm (4 digits, e.g. ``Decimal("26.59")``)."""
        self._command(ne1000.Diameter(self._address, Decimal(diameter_mm)))

    def set_direction(self, direction: PumpDirection = PumpDirection.INFUSE) -> None:
        """DIR."""
        self._command(ne1000.Direction(self._address, direction))

    def set_rate(self, rate_ul_h: int) -> Decimal:
        """RAT in ``rate_unit``; returns the rate the pump realises, uL/h (module docstring).

        Raises
        ------
        ValueError
            If the rate cannot be sent (0, or beyond the unit's 4 digits).
        Ne1000RejectedError
            ``?OOR`` if the pump's range (set by the diameter) excludes it.
        """
        value, realised = quantise_rate_ul_h(rate_ul_h, self._rate_unit)
        self._command(ne1000.Rate(self._address, value, self._rate_unit))
        return realised

    def rate_ul_h(self) -> Decimal:
        """RAT query: the rate the pump is set to, uL/h."""
        return ne1000.RateData.parse(self._command(ne1000.Rate(self._address)).data).rate_ul_h

    def set_volume(self, volume: Decimal, unit: VolumeUnit = VolumeUnit.ML) -> None:
        """VOL: the volume to dispense (the pump stops when it is reached), in ``unit``; 0 clears
        the target (the pump infuses until stopped, as a TIVA pump must)."""
        self._command(ne1000.Volume(self._address, unit=unit))
        self._command(ne1000.Volume(self._address, Decimal(volume)))

    def infused_ul(self) -> Decimal:
        """DIS: volume infused since the last :meth:`clear_infused`, uL (the pump's 4 digits)."""
        data = self._command(ne1000.Dispensed(self._address)).data
        return ne1000.DispensedData.parse(data).infused_ul

    def clear_infused(self) -> None:
        """CLD INF."""
        self._command(ne1000.ClearDispensed(self._address, PumpDirection.INFUSE))

    def run(self) -> Ne1000Status:
        """RUN; returns the status character after it."""
        return self._command(ne1000.Run(self._address)).status

    def stop(self) -> Ne1000Status:
        """STP; returns the status character after it."""
        return self._command(ne1000.Stop(self._address)).status

    # ---------------------------------------------------------------- keep-alive

    def keep_alive(self, now_s: float | None = None) -> bool:
        """Send a status query if ``keepalive_period_s`` passed since the last valid exchange.

        Parameters
        ----------
        now_s : float or None
            The caller's monotonic time (the driver's clock); None reads the clock.

        Returns
        -------
        bool
            True if a query was sent.
        """
        now = self._clock() if now_s is None else now_s
        with self._lock:
            last = self._last_exchange_s
            if last is not None and now - last < self._keepalive_period_s:
                self._drain()
                return False
            self.status()
            return True

    def receive(self) -> list[Ne1000AlarmEvent]:
        """Handle what has arrived without sending anything (auto-alarms); returns
        :meth:`take_events`. The gateway calls it each tick between commands.

        Raises
        ------
        Ne1000CommError
            If the port fails.
        """
        with self._lock:
            self._drain()
        return self.take_events()

    def start_keepalive_thread(self) -> None:
        """Call :meth:`keep_alive` from a daemon thread until :meth:`close`; a failure is kept in
        :attr:`keepalive_error` (the thread goes on: the next query may succeed)."""
        if self._keepalive_thread is not None:
            return
        self._keepalive_stop.clear()

        def loop() -> None:
            while not self._keepalive_stop.wait(self._keepalive_period_s / 4):
                try:
                    self.keep_alive()
                except Ne1000DriverError as error:
                    self.keepalive_error = error

        self._keepalive_thread = threading.Thread(target=loop, name="ne1000-keepalive", daemon=True)
        self._keepalive_thread.start()

    def stop_keepalive_thread(self) -> None:
        """Stop the keep-alive thread (idempotent); the pump times out unless queried."""
        self._keepalive_stop.set()
        if self._keepalive_thread is not None:
            self._keepalive_thread.join()
            self._keepalive_thread = None

    def close(self) -> None:
        """Stop the keep-alive thread and close the port (idempotent). The pump is left in safe
        mode: without keep-alives it stops and alarms after its timeout."""
        self.stop_keepalive_thread()
        super().close()

    # ---------------------------------------------------------------- exchange

    def _command(self, command: ne1000.Command) -> Reply:
        text = command.text()
        frame = command.encode()
        with self._lock:
            self._counts["commands"] += 1
            self._drain()
            reply = None
            for attempt in range(1 + self._retries):
                if attempt:
                    self._counts["retries"] += 1
                self._counts["attempts"] += 1
                self._io(lambda: self._port.write(frame), text)
                reply = self._await_reply(text)
                if reply is None:
                    self._counts["timeouts"] += 1
                elif reply.error is ErrorCode.COMMUNICATION:
                    self._counts["com_errors"] += 1
                else:
                    break
            else:
                self._fault(
                    f"command {text!r}: no valid reply in {1 + self._retries} attempts of "
                    f"{self._reply_timeout_s} s"
                )
            assert reply is not None
            self._comm_fault = False
            self._last_exchange_s = self._clock()
            self._last_status = reply.status
            if reply.alarm is not None:
                self._alarm(reply.alarm, solicited=True)
                raise Ne1000AlarmError(text, reply.alarm)
            if reply.error is not None:
                raise Ne1000RejectedError(text, reply.error, reply.status)
            return reply

    def _await_reply(self, text: str) -> Reply | None:
        deadline = time.monotonic() + self._reply_timeout_s
        while not self._inbox:
            self._decode(self._io(self._read_some, text))
            if not self._inbox and time.monotonic() >= deadline:
                self._parser.flush()  # a partial frame at the deadline will not complete
                return None
        return self._inbox.popleft()  # later frames of the same read wait for the drain

    def _read_some(self) -> bytes:
        return self._port.read(max(1, self._port.in_waiting))

    def _decode(self, data: bytes) -> None:
        """Feed the parser; valid replies of this pump go to the inbox, others are counted."""
        for payload in self._parser.feed(data):
            try:
                reply = ne1000.decode_reply(payload)
            except ne1000.Ne1000Error:
                self._counts["bad_replies"] += 1
                continue
            if reply.address != self._address:
                self._counts["bad_replies"] += 1
                continue
            self._inbox.append(reply)

    def _drain(self) -> None:
        """Handle what arrived outside an exchange (auto-alarms, late replies)."""
        pending = self._io(lambda: self._port.in_waiting, "(drain)")
        if pending:
            self._decode(self._io(lambda: self._port.read(pending), "(drain)"))
        while self._inbox:
            reply = self._inbox.popleft()
            self._counts["unsolicited"] += 1
            self._last_status = reply.status
            if reply.alarm is not None:
                self._alarm(reply.alarm, solicited=False)

    def _alarm(self, alarm: AlarmCode, *, solicited: bool) -> None:
        self._counts["alarms"] += 1
        self._events.append(Ne1000AlarmEvent(self._clock(), alarm, solicited))

    def _io(self, operation: Callable[[], _T], text: str) -> _T:
        try:
            return operation()
        except PORT_ERRORS as error:
            self._fault(f"command {text!r}: port failed ({error})", error)

    def _fault(self, message: str, cause: BaseException | None = None) -> NoReturn:
        self._comm_fault = True
        self._counts["comm_faults"] += 1
        raise Ne1000CommError(message) from cause
