"""What the controller knows of its devices, transport-free: the latest frames of the two pumps
(PUMP_STATUS with its CmdSeqAck, PUMP_VOLUME) and of the BIS monitor (BIS_PROC1..3), the
simulation time at which each arrived (so a BIS has an age), and the EMCY frames received since
the last tick. The owner feeds delivered frames (:meth:`DeviceClients.update`) with the current
simulation time and reads :meth:`DeviceClients.tick_inputs` for
:class:`controllers.supervisor.ControllerCore`. The controller process feeds it from the bus,
the in-process loop from the emulator core's frames: the same path.
"""

from __future__ import annotations

import dataclasses

from controllers.supervisor import PumpObservation, TickInputs
from protocols.frames import (
    BisProc1,
    BisProc2,
    BisProc3,
    Emcy,
    Frame,
    Heartbeat,
    NmtState,
    PumpStatus,
    PumpVolume,
)
from protocols.ids import DEVICE_NODE_IDS, PUMP_NODE_IDS

__all__ = ["DeviceClients", "MonitorClient", "PumpClient"]


@dataclasses.dataclass
class PumpClient:
    """What the controller knows of one pump: its latest PUMP_STATUS and PUMP_VOLUME (with the
    simulation time each arrived, s)."""

    node_id: int
    status: PumpStatus | None = None
    status_t_s: float | None = None
    volume: PumpVolume | None = None
    volume_t_s: float | None = None

    @property
    def cmd_seq_ack(self) -> int | None:
        """The pump's last accepted CmdSeq (None before its first PUMP_STATUS)."""
        return None if self.status is None else self.status.cmd_seq_ack

    def update(self, frame: PumpStatus | PumpVolume, t_s: float) -> None:
        if isinstance(frame, PumpStatus):
            self.status, self.status_t_s = frame, t_s
        else:
            self.volume, self.volume_t_s = frame, t_s

    def observation(self) -> PumpObservation:
        return PumpObservation(self.status, self.volume)


@dataclasses.dataclass
class MonitorClient:
    """What the controller knows of the BIS monitor: its latest BIS_PROC1..3 (with the
    simulation time each arrived, s)."""

    bis1: BisProc1 | None = None
    bis1_t_s: float | None = None
    bis2: BisProc2 | None = None
    bis3: BisProc3 | None = None
    bis3_t_s: float | None = None

    def bis_age_s(self, t_s: float) -> float | None:
        """Age of the latest BIS_PROC1 at ``t_s``, s (None before the first)."""
        return None if self.bis1_t_s is None else t_s - self.bis1_t_s

    def update(self, frame: BisProc1 | BisProc2 | BisProc3, t_s: float) -> None:
        if isinstance(frame, BisProc1):
            self.bis1, self.bis1_t_s = frame, t_s
        elif isinstance(frame, BisProc2):
            self.bis2 = frame
        else:
            self.bis3, self.bis3_t_s = frame, t_s


class DeviceClients:
    """The two pump clients, the monitor client and the EMCY frames not yet handed to a tick."""

    def __init__(self) -> None:
        self.pumps = {node: PumpClient(node) for node in PUMP_NODE_IDS}
        self.monitor = MonitorClient()
        self._emcy: list[Emcy] = []
        #: every device EMCY received, with the simulation time, s
        self.emcy_log: list[tuple[float, Emcy]] = []
        #: each device's NMT state in its latest heartbeat
        self.nmt: dict[int, NmtState] = {}

    def update(self, frame: Frame, t_s: float) -> None:
        """Take one delivered frame received at simulation time ``t_s`` (others are ignored)."""
        if isinstance(frame, PumpStatus | PumpVolume):
            self.pumps[frame.node_id].update(frame, t_s)
        elif isinstance(frame, BisProc1 | BisProc2 | BisProc3):
            self.monitor.update(frame, t_s)
        elif isinstance(frame, Emcy) and frame.node_id in DEVICE_NODE_IDS:
            self._emcy.append(frame)
            self.emcy_log.append((t_s, frame))
        elif isinstance(frame, Heartbeat) and frame.node_id in DEVICE_NODE_IDS:
            self.nmt[frame.node_id] = frame.state

    def tick_inputs(self, t_s: float) -> TickInputs:
        """The inputs of tick ``t_s``; hands over (and forgets) the pending EMCY frames."""
        emcy, self._emcy = tuple(self._emcy), []
        return TickInputs(
            t_s=t_s,
            bis1=self.monitor.bis1,
            bis1_received_t_s=self.monitor.bis1_t_s,
            bis3=self.monitor.bis3,
            pumps={node: pump.observation() for node, pump in self.pumps.items()},
            emcy=emcy,
            nmt=dict(self.nmt),
        )
