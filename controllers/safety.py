"""The controller's safety monitor: does each pump do what the controller commanded?

Independent of any authentication of the bus, every tick it compares what each pump reports
with what the controller commanded, and it re-reads the pumps' safety objects. Transport-free:
the owner (:class:`controllers.supervisor.ControllerCore`) feeds it the tick's frames and the
commands it sent; the SDO reads themselves are the controller process's (or the in-process
loop's), on the nodes :meth:`SafetyMonitor.rereads_due` names.

Rules (``protocols/PROTOCOL.md``, "Safety monitor of the controller"):

- **Rate.** A pump that reports INFUSING must report at most the largest rate the controller
  had in force over the last :data:`ACK_WINDOW_S`, within :data:`RATE_TOLERANCE` (the pump
  applies a command when it arrives: at SIM_ACK in lockstep, so the status of tick t shows the
  command of tick t - 1; the window allows one more tick for real time). A pump in BOLUS is
  always a finding: the controller never sends BOLUS.
- **Command sequence.** The pump's CmdSeqAck must be a CmdSeq the controller sent to it (or 0
  before its first command): any other value means that someone else's command was accepted.
- **NMT state.** After the boot, the heartbeat of every pump must say Operational (after a
  safety stop: Pre-operational); any other state is a finding (once per change), and the
  pump's safety objects are re-read.
- **Safety objects.** Drug code, concentration, maximum rate, cmd_timeout and fallback policy
  are re-read after any NMT state change of the pump and every :data:`REREAD_PERIOD_S`; a
  value that differs from the one read at boot is a finding.

A finding is a safety event. The controller's supervisor then stops the pump concerned: NMT
Enter pre-operational (which stops an infusion at once, and which no E2E counter can block,
so it works even when a second sender has taken over the pump's PUMP_CMD stream), then
SET_RATE 0 and STOP; it keeps it there (a pump seen Operational again is sent back), never
increases the other pump's rate again (its model assumed both drugs as commanded), and goes on
supervising both.
"""

from __future__ import annotations

import enum
import itertools
from collections import deque
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Final

from protocols.frames import NmtState, PumpState, PumpStatus

__all__ = [
    "ACK_WINDOW_S",
    "REREAD_PERIOD_S",
    "SAFETY_OBJECTS",
    "SafetyFinding",
    "SafetyKind",
    "SafetyMonitor",
]

#: how long a pump may take to apply a command, s of simulation time
ACK_WINDOW_S: Final = 2.0
#: the safety objects are re-read at least this often, s of simulation time
REREAD_PERIOD_S: Final = 30.0
#: the pump's safety objects, as :class:`controllers.supervisor.PumpSetup` names them
SAFETY_OBJECTS: Final = (
    "drug_code",
    "concentration_ug_ml",
    "max_rate_ul_h",
    "cmd_timeout_ms",
    "fallback",
)
#: how far above the commanded rate a pump may realise it: 0.1 % and 1 uL/h (an emulated pump
#: realises it exactly; a bridged NE-1000 on its 4-significant-digit grid, within 0.05 %)
RATE_TOLERANCE: Final = 0.001
#: CmdSeq values remembered per pump (more than a window's worth of commands)
_SENT_MEMORY: Final = 16
_TIME_EPS_S: Final = 1e-9


class SafetyKind(enum.Enum):
    """What a finding is about; the values are the event kinds of the controller's record."""

    RATE_MISMATCH = "safety-rate-mismatch"
    FOREIGN_COMMAND = "safety-foreign-command"
    NMT_CHANGE = "safety-nmt-change"
    CONFIG_CHANGE = "safety-config-change"


@dataclass(frozen=True)
class SafetyFinding:
    t_s: float
    kind: SafetyKind
    node_id: int
    message: str


class _Pump:
    def __init__(self, node_id: int, config: Mapping[str, int]) -> None:
        self.node_id = node_id
        self.config = dict(config)
        self.rates: deque[tuple[float, int]] = deque()  # (t_s, rate in force from t_s), uL/h
        self.sent: deque[int] = deque([0], maxlen=_SENT_MEMORY)
        self.nmt: NmtState | None = None
        self.expected_nmt = NmtState.OPERATIONAL
        self.last_read_t_s: float | None = None
        self.reread_pending = False
        self.reported: set[SafetyKind] = set()


class SafetyMonitor:
    """The rules of the module docstring for a set of pumps.

    Parameters
    ----------
    configs
        Per pump node id, its safety objects as read at boot (:data:`SAFETY_OBJECTS`).
    ack_window_s, reread_period_s
        See :data:`ACK_WINDOW_S` and :data:`REREAD_PERIOD_S`.
    """

    def __init__(
        self,
        configs: Mapping[int, Mapping[str, int]],
        ack_window_s: float = ACK_WINDOW_S,
        reread_period_s: float = REREAD_PERIOD_S,
    ) -> None:
        self._pumps = {node: _Pump(node, config) for node, config in configs.items()}
        self.ack_window_s = float(ack_window_s)
        self.reread_period_s = float(reread_period_s)

    # ---------------------------------------------------------------- what the controller did

    def commanded(self, t_s: float, node_id: int, rate_ul_h: int, cmd_seqs: Iterable[int]) -> None:
        """The rate the controller has in force on pump ``node_id`` from ``t_s`` on, and the
        CmdSeq values of the commands it sent at ``t_s``."""
        pump = self._pumps[node_id]
        pump.rates.append((t_s, rate_ul_h))
        # keep the rates in force over the last window (and one more tick, for the check)
        while len(pump.rates) > 1 and pump.rates[1][0] < t_s - self.ack_window_s - 1.0:
            pump.rates.popleft()
        pump.sent.extend(cmd_seqs)

    def _allowed_ul_h(self, pump: _Pump, t_s: float) -> int:
        """The largest rate in force at some time of [t_s - window, t_s)."""
        start = t_s - self.ack_window_s + _TIME_EPS_S
        allowed = pump.rates[-1][1]  # the latest rate is in force until now
        for (_, rate), (end, _) in itertools.pairwise(pump.rates):
            if end > start and rate > allowed:  # each earlier one until the next one's start
                allowed = rate
        return allowed

    # ---------------------------------------------------------------- what the pumps report

    def check(
        self,
        t_s: float,
        statuses: Mapping[int, PumpStatus | None],
        nmt: Mapping[int, NmtState | None],
    ) -> list[SafetyFinding]:
        """The findings of tick ``t_s`` from the pumps' latest PUMP_STATUS and heartbeat
        states (after the boot: the first tick commands, it checks nothing)."""
        findings: list[SafetyFinding | None] = []
        for node, pump in self._pumps.items():
            if not pump.rates:
                continue
            status = statuses.get(node)
            if status is not None:
                findings += self._check_status(t_s, pump, status)
            state = nmt.get(node)
            if state is not None and state != pump.nmt:
                if state is not pump.expected_nmt and pump.nmt is not None:
                    findings.append(
                        self._finding(
                            t_s,
                            pump,
                            SafetyKind.NMT_CHANGE,
                            f"heartbeat says {state.name}, not commanded by the controller",
                            once=False,
                        )
                    )
                pump.reread_pending = pump.nmt is not None
                pump.nmt = state
        return [f for f in findings if f is not None]

    def expect_nmt(self, node_id: int, state: NmtState) -> None:
        """The controller itself put pump ``node_id`` in ``state`` (its safety stop)."""
        self._pumps[node_id].expected_nmt = state

    def _check_status(self, t_s: float, pump: _Pump, status: PumpStatus) -> list[SafetyFinding]:
        findings: list[SafetyFinding | None] = []
        if status.state is PumpState.BOLUS:
            findings.append(
                self._finding(
                    t_s, pump, SafetyKind.RATE_MISMATCH, "BOLUS, never commanded by the controller"
                )
            )
        elif status.state is PumpState.INFUSING and status.rate_ul_h > (
            (allowed := self._allowed_ul_h(pump, t_s)) * (1.0 + RATE_TOLERANCE) + 1
        ):
            findings.append(
                self._finding(
                    t_s,
                    pump,
                    SafetyKind.RATE_MISMATCH,
                    f"reports {status.rate_ul_h} uL/h, more than the {allowed} uL/h the "
                    f"controller had in force over the last {self.ack_window_s:g} s",
                )
            )
        if status.cmd_seq_ack not in pump.sent:
            findings.append(
                self._finding(
                    t_s,
                    pump,
                    SafetyKind.FOREIGN_COMMAND,
                    f"CmdSeqAck {status.cmd_seq_ack}: a CmdSeq the controller never sent "
                    "(another sender's command was accepted)",
                )
            )
        return [f for f in findings if f is not None]

    def _finding(
        self, t_s: float, pump: _Pump, kind: SafetyKind, message: str, once: bool = True
    ) -> SafetyFinding | None:
        """A finding, reported once per kind and pump (NMT changes: every change)."""
        if once and kind in pump.reported:
            return None
        pump.reported.add(kind)
        return SafetyFinding(t_s, kind, pump.node_id, message)

    # ---------------------------------------------------------------- the safety objects

    def rereads_due(self, t_s: float) -> tuple[int, ...]:
        """The pumps whose safety objects are to be re-read at ``t_s``."""
        due = []
        for node, pump in self._pumps.items():
            if pump.last_read_t_s is None:
                pump.last_read_t_s = t_s  # the boot's reads
            elif pump.reread_pending or t_s - pump.last_read_t_s >= self.reread_period_s:
                due.append(node)
        return tuple(due)

    def config_read(
        self, t_s: float, node_id: int, values: Mapping[str, int]
    ) -> list[SafetyFinding]:
        """The safety objects of pump ``node_id`` as re-read at ``t_s``: a finding for every
        value that differs from the boot's."""
        pump = self._pumps[node_id]
        pump.last_read_t_s = t_s
        pump.reread_pending = False
        changed = [
            f"{name} {pump.config[name]} -> {values[name]}"
            for name in SAFETY_OBJECTS
            if name in values and name in pump.config and int(values[name]) != pump.config[name]
        ]
        if not changed:
            return []
        finding = self._finding(
            t_s,
            pump,
            SafetyKind.CONFIG_CHANGE,
            "safety objects changed since the boot: " + ", ".join(changed),
            once=False,
        )
        pump.config.update({k: int(v) for k, v in values.items() if k in pump.config})
        return [] if finding is None else [finding]
