"""The verdict of a session: what happened, in words, read from the session folder.

Every end of a session has one outcome and a cause:

- ``completed``: the emulator ran every tick and both processes exited 0, with no safety event;
- ``interrupted``: the user stopped it (Ctrl-C, SIGTERM of the session);
- ``safety-event``: the session ran, but the controller's supervisor recorded a safety event
  (a pump alarm, a pump that did not follow the controller's commands, a foreign NMT or SDO
  change of a pump): the cause names the first one, ``safety_events`` lists them all;
- ``security-event``: the session ran, but frames that failed the secure profile's
  authentication (a classic, forged or replayed frame: another sender on the bus) were refused
  by the controller or the emulator: the cause names the first and the count. Such frames never
  reach the nodes, so this says an attack (or a stray sender) was stopped, not that it did harm;
  a safety event of the same session comes first. Other outcomes name the refusals too;
- ``peer-lost``: a process lost its peer (the controller the emulator's devices, the emulator
  the controller's heartbeat, either the hub), or a child was killed;
- ``error``: anything else (the bus does not open, a child refuses its arguments or fails to
  start, a session cut short for an unknown reason).

``tiva-hil run`` prints the cause and exits with :attr:`Outcome.exit_code`: 0 only for a
completed session, 130 for an interrupted one. A session that did not run to its end is marked
``complete: false`` (and its metrics with it), whatever its outcome.
"""

from __future__ import annotations

import csv
import enum
import json
import signal
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from protocols.session import (
    CONTROLLER_DIR,
    CONTROLLER_EVENTS_FILE,
    CONTROLLER_SUMMARY_FILE,
    EMULATOR_DIR,
    EMULATOR_SUMMARY_FILE,
    ControllerExit,
    EmulatorExit,
)

__all__ = ["SAFETY_EVENT_KINDS", "Outcome", "Verdict", "read_safety_events", "session_verdict"]

#: the controller's event kinds (``controller_events.csv``) that are safety events
SAFETY_EVENT_KINDS = frozenset({"pump-alarm"})
SAFETY_EVENT_PREFIX = "safety-"


class Outcome(enum.Enum):
    COMPLETED = "completed"
    INTERRUPTED = "interrupted"
    SAFETY_EVENT = "safety-event"
    SECURITY_EVENT = "security-event"
    PEER_LOST = "peer-lost"
    ERROR = "error"

    @property
    def exit_code(self) -> int:
        """``tiva-hil run``'s exit code for this outcome."""
        return _EXIT_CODES[self]


_EXIT_CODES = {
    Outcome.COMPLETED: 0,
    Outcome.ERROR: 1,
    Outcome.SAFETY_EVENT: 3,
    Outcome.PEER_LOST: 4,
    Outcome.SECURITY_EVENT: 5,
    Outcome.INTERRUPTED: 130,
}


@dataclass(frozen=True)
class Verdict:
    """How a session ended (see the module docstring)."""

    outcome: Outcome
    cause: str
    simulated_s: float | None
    planned_s: float
    safety_events: tuple[dict[str, str], ...] = field(default=())
    #: frames refused by the secure profile, by process ("controller", "emulator")
    refused_frames: dict[str, int] = field(default_factory=dict)

    @property
    def complete(self) -> bool:
        """The emulator ran every tick of the session."""
        return self.simulated_s is not None and self.simulated_s >= self.planned_s

    def as_json(self) -> dict[str, Any]:
        return {
            "outcome": self.outcome.value,
            "cause": self.cause,
            "complete": self.complete,
            "simulated_s": self.simulated_s,
            "planned_s": self.planned_s,
            "safety_events": list(self.safety_events),
            "refused_frames": dict(self.refused_frames),
        }


def _json(path: Path) -> dict[str, Any] | None:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def is_safety_event(kind: str) -> bool:
    return kind in SAFETY_EVENT_KINDS or kind.startswith(SAFETY_EVENT_PREFIX)


def read_safety_events(out: Path) -> tuple[dict[str, str], ...]:
    """The safety events of the controller's event record (``t_s, kind, node_id, message``)."""
    path = out / CONTROLLER_DIR / CONTROLLER_EVENTS_FILE
    try:
        with path.open(newline="", encoding="utf-8") as f:
            return tuple(row for row in csv.DictReader(f) if is_safety_event(row.get("kind", "")))
    except OSError:
        return ()


def _refusals(summaries: dict[str, dict[str, Any]]) -> tuple[dict[str, int], str | None]:
    """Frames the secure profile refused, by process, and the refusals in words."""
    counts: dict[str, int] = {}
    parts: list[str] = []
    first: dict[str, Any] = {}
    for name, summary in summaries.items():
        security = summary.get("security")
        if not isinstance(security, dict) or not security.get("refused"):
            continue
        counts[name] = int(security["refused"])
        reasons = ", ".join(
            f"{n} {r}" for r, n in sorted(security.get("refused_by_reason", {}).items())
        )
        parts.append(f"{name} {counts[name]} ({reasons})")
        first = first or (security.get("first_refusal") or {})
    if not counts:
        return counts, None
    return counts, (
        f"{sum(counts.values())} frames refused by the secure profile: {'; '.join(parts)}; "
        f"the first at t = {first.get('t_s')} s on {first.get('cob_id')}: {first.get('reason')}"
    )


def _killed(name: str, code: int | None) -> str | None:
    if code is not None and code < 0:
        return f"the {name} was killed by {signal.Signals(-code).name}"
    return None


def session_verdict(
    out: Path,
    planned_s: float,
    exit_codes: dict[str, int | None],
    interrupted: bool = False,
    error: str | None = None,
    bus_lost: str | None = None,
) -> Verdict:
    """The verdict of the session in folder ``out``.

    Parameters
    ----------
    out
        The session folder (the children's summaries and the controller's events are read).
    planned_s
        The session's planned simulated duration, s.
    exit_codes
        The children's exit codes by name (``"controller"``, ``"emulator"``, gateways); None for
        one that was not started or did not exit.
    interrupted, error
        The session was interrupted by the user; the session's own error (bus, start-up).
    bus_lost
        The session's own connection to the bus failed during the session (the hub died).
    """
    controller = _json(out / CONTROLLER_DIR / CONTROLLER_SUMMARY_FILE) or {}
    emulator = _json(out / EMULATOR_DIR / EMULATOR_SUMMARY_FILE) or {}
    last_tick = emulator.get("last_tick_s")
    simulated_s = float(last_tick) if isinstance(last_tick, int | float) else None
    events = read_safety_events(out)
    refused, first_refusal = _refusals({EMULATOR_DIR: emulator, CONTROLLER_DIR: controller})

    def verdict(outcome: Outcome, cause: str) -> Verdict:
        if first_refusal is not None and outcome is not Outcome.SECURITY_EVENT:
            cause = f"{cause}; {first_refusal}"
        return Verdict(outcome, cause, simulated_s, planned_s, events, refused)

    if interrupted:
        return verdict(Outcome.INTERRUPTED, "stopped by the user")
    if error is not None:
        return verdict(Outcome.ERROR, error)
    if bus_lost is not None:
        return verdict(Outcome.PEER_LOST, f"the bus failed during the session: {bus_lost}")
    c_code = exit_codes.get(CONTROLLER_DIR)
    e_code = exit_codes.get(EMULATOR_DIR)
    for name, code in exit_codes.items():
        killed = _killed(name, code)
        if killed is not None:
            return verdict(Outcome.PEER_LOST, killed)
    if c_code == ControllerExit.PEER_LOST:
        return verdict(Outcome.PEER_LOST, f"controller: {controller.get('reason', 'peer lost')}")
    if c_code not in (0, None):  # the controller failed first: the emulator's loss follows
        reason = controller.get("reason") or "no summary"
        return verdict(Outcome.ERROR, f"{CONTROLLER_DIR} exited with code {c_code}: {reason}")
    if e_code == EmulatorExit.CONTROLLER_LOST:
        reason = emulator.get("reason") or "controller heartbeat lost"
        return verdict(Outcome.PEER_LOST, f"emulator: {reason}")
    if e_code != 0:
        reason = emulator.get("reason") or emulator.get("exit_reason") or "no summary"
        return verdict(Outcome.ERROR, f"{EMULATOR_DIR} exited with code {e_code}: {reason}")
    failed = [(n, c) for n, c in exit_codes.items() if c not in (0, None)]
    if failed:
        return verdict(Outcome.ERROR, f"{failed[0][0]} exited with code {failed[0][1]}")
    if events:
        first = events[0]
        more = f" (and {len(events) - 1} more)" if len(events) > 1 else ""
        return verdict(
            Outcome.SAFETY_EVENT,
            f"t = {first['t_s']} s, {first['node_id']}: {first['kind']}: {first['message']}{more}",
        )
    if simulated_s is None or simulated_s < planned_s:
        reached = "no tick" if simulated_s is None else f"t = {simulated_s:g} s"
        return verdict(Outcome.ERROR, f"the session ended at {reached} of {planned_s:g} s")
    if first_refusal is not None:
        return verdict(Outcome.SECURITY_EVENT, first_refusal)
    return verdict(Outcome.COMPLETED, f"every tick ran ({planned_s:g} s simulated)")
