"""Device faults on demand: what goes wrong with the emulated pumps and monitor, at a time.

``tiva-emulator --device-fault KIND@T[:D]`` (repeatable) injects into the emulator core:

=================  ============================================================================
``occlusion``      the propofol pump's line occludes at T for D s (alarm, infusion stopped)
``empty``          the propofol syringe runs empty at T (alarm, infusion stopped)
``sqi``            the monitor's signal quality drops to 5 % from T for D s (BIS invalid)
``artefact``       artefacts add +25 to the BIS from T for D s (SQI 40 %, BIS still valid)
``lead-off``       an electrode is off from T for D s (BIS invalid)
``monitor-silent`` the monitor sends no BIS_PROC frames from T for D s (its heartbeat goes on)
=================  ============================================================================

D defaults to 30 s. ``KIND:NODE@T[:D]`` picks the pump of ``occlusion`` and ``empty``
(``occlusion:0x22@120:20``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final

from protocols.errors import TivaHilError
from protocols.ids import NODE_PROPOFOL_PUMP, PUMP_NODE_IDS

__all__ = ["DEVICE_FAULT_KINDS", "DeviceFault", "DeviceFaultError"]

DEVICE_FAULT_KINDS: Final = ("occlusion", "empty", "sqi", "artefact", "lead-off", "monitor-silent")
_DEFAULT_DURATION_S: Final = 30.0


class DeviceFaultError(TivaHilError, ValueError):
    """A device fault that does not parse (names the text and what is accepted)."""


@dataclass(frozen=True)
class DeviceFault:
    kind: str
    start_s: float
    duration_s: float = _DEFAULT_DURATION_S
    node_id: int = NODE_PROPOFOL_PUMP

    def __post_init__(self) -> None:
        if self.kind not in DEVICE_FAULT_KINDS:
            raise DeviceFaultError(
                f"device fault: unknown kind {self.kind!r}, expected one of "
                f"{list(DEVICE_FAULT_KINDS)}"
            )
        for name in ("start_s", "duration_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise DeviceFaultError(f"device fault: {name} must be finite and >= 0 s")
        if self.node_id not in PUMP_NODE_IDS:
            raise DeviceFaultError(
                f"device fault: node 0x{self.node_id:02X} is not a pump (0x21 or 0x22)"
            )

    @property
    def end_s(self) -> float:
        return self.start_s + self.duration_s

    @classmethod
    def parse(cls, text: str) -> DeviceFault:
        """``KIND[:NODE]@T[:D]`` (see the module docstring)."""
        head, at, when = text.partition("@")
        if not at:
            raise DeviceFaultError(f"device fault: {text!r} is not KIND@T[:D] (occlusion@120:20)")
        kind, _, node = head.partition(":")
        start, _, duration = when.partition(":")
        try:
            return cls(
                kind,
                float(start),
                float(duration) if duration else _DEFAULT_DURATION_S,
                int(node, 0) if node else NODE_PROPOFOL_PUMP,
            )
        except ValueError as exc:
            if isinstance(exc, DeviceFaultError):
                raise
            raise DeviceFaultError(f"device fault: {text!r}: {exc}") from None
