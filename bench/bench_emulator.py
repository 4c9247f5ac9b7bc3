"""Lockstep speed of the emulator side, as simulated seconds per wall second, against the
transport-free tick (the baseline), all measured in this run.

- baseline: ``EmulatorCore.advance`` + the tick's frames encoded + ``record`` per tick, in
  this process (what a tick costs without a bus);
- virtual: the :class:`~bridge.processes.emulator.Emulator` in a thread on python-can's
  ``virtual`` bus, a minimal controller in this thread (KEEPALIVE to both pumps, heartbeat,
  SIM_ACK per tick: no control law, so the figure is the emulator and transport cost);
- hub: ``tiva-emulator`` as a child process on a hub child process
  (``bridge.processes.hub.HubProcess``, configured by ``bus_environment``), the same minimal
  controller in this process: the shape of
  a bench session.

Clock: time.perf_counter (monotonic), from SIM_CLOCK(0) to SIM_CLOCK(finished). Run:
``.venv/bin/python bench/bench_emulator.py [--ticks N]``.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import threading
import time
import uuid

import can

from bridge.bus import open_bus
from bridge.hub import bus_environment
from bridge.node import Endpoint
from bridge.processes.emulator import Emulator
from bridge.processes.hub import HubProcess
from patient_emulator.emulator_core import EmulatorCore
from patient_emulator.models.pk import Covariates, Sex
from patient_emulator.models.spec import nominal_spec
from protocols.e2e_p11 import E2ECounter
from protocols.frames import (
    ClockState,
    Heartbeat,
    Nmt,
    NmtCommand,
    NmtState,
    PumpCmd,
    PumpCommand,
    SimAck,
)

SPEC = nominal_spec(Covariates(35.0, 170.0, 70.0, Sex.parse("M")))
WAIT_S = 30.0


def baseline(n_ticks: int) -> float:
    """Simulated s per wall s of the transport-free tick."""
    core = EmulatorCore(SPEC)
    counters: dict[int, E2ECounter] = {}

    def encode(frame) -> bytes:  # type: ignore[no-untyped-def]
        return counters.setdefault(frame.cob_id, E2ECounter()).stamp(frame).encode()

    core.boot()
    start = time.perf_counter()
    for t in range(n_ticks + 1):
        r = core.advance(float(t))
        if t == 0:
            for node in (0x21, 0x22):
                core.nmt_command(node, NmtCommand.START)
            core.apply_command(0x21, PumpCmd.set_rate(0x21, 1, 100_000))
            core.apply_command(0x21, PumpCmd(0x21, PumpCommand.RUN, 2))
        for pump in (r.propofol, r.remifentanil):
            encode(pump.status)
            encode(pump.volume)
        for frame in (r.bis_proc1, r.bis_proc2, r.bis_proc3):
            encode(frame)
        for node in (0x21, 0x22):
            core.apply_command(node, PumpCmd(node, PumpCommand.KEEPALIVE, 2))
        core.heartbeat_received(0x01)
        core.record()
    return n_ticks / (time.perf_counter() - start)


def drive(bus: can.BusABC) -> tuple[float, int]:
    """The minimal controller: returns simulated s per wall s and the number of ticks."""
    ep = Endpoint(bus, name="bench-controller")
    state = {"t_ms": -1, "tick_done": False, "finished": False}

    def on_clock(r) -> None:  # type: ignore[no-untyped-def]
        state["t_ms"] = r.frame.t_ms
        state["tick_done"] = False
        state["finished"] = r.frame.state is ClockState.FINISHED

    def on_monitor_heartbeat(r) -> None:  # type: ignore[no-untyped-def]
        state["tick_done"] = r.frame.state is not NmtState.BOOTUP  # the tick's last frame

    ep.on(0x010, on_clock)
    ep.on(0x730, on_monitor_heartbeat)
    for cob in (0x1A1, 0x2A1, 0x1A2, 0x2A2, 0x1B0, 0x2B0, 0x3B0):
        ep.on(cob, lambda r: None)
    deadline = time.monotonic() + WAIT_S
    while state["t_ms"] != 0:  # heartbeat every 0.2 s until SIM_CLOCK(0)
        ep.send(Heartbeat(0x01, NmtState.OPERATIONAL))
        ep.poll(0.2)
        if time.monotonic() > deadline:
            raise RuntimeError("no SIM_CLOCK(0) from the emulator")
    start = time.perf_counter()
    ticks = 0
    while True:
        while not (state["tick_done"] or state["finished"]):
            if ep.poll(WAIT_S) == 0:
                raise RuntimeError(f"the emulator went silent at {state['t_ms']} ms")
        if state["finished"]:
            break
        state["tick_done"] = False
        if state["t_ms"] == 0:
            ep.send(Nmt(NmtCommand.START, 0))
            ep.send(PumpCmd.set_rate(0x21, 1, 100_000))
            ep.send(PumpCmd(0x21, PumpCommand.RUN, 2))
            ep.send(PumpCmd(0x22, PumpCommand.KEEPALIVE, 0))
        else:
            ep.send(PumpCmd(0x21, PumpCommand.KEEPALIVE, 2))
            ep.send(PumpCmd(0x22, PumpCommand.KEEPALIVE, 0))
        ep.send(Heartbeat(0x01, NmtState.OPERATIONAL))
        ep.send(SimAck(int(state["t_ms"]), 0x01))
        ticks += 1
    elapsed = time.perf_counter() - start
    assert ep.counts.bad_count() == 0, ep.counts
    return (ticks - 1) / elapsed, ticks


def on_virtual(n_ticks: int) -> float:
    channel = f"bench-emulator-{uuid.uuid4().hex}"
    emu_bus = can.Bus(interface="virtual", channel=channel)
    ctl_bus = can.Bus(interface="virtual", channel=channel)
    emulator = Emulator(emu_bus, EmulatorCore(SPEC), t_end_s=float(n_ticks))
    thread = threading.Thread(target=emulator.run, daemon=True)
    thread.start()
    try:
        speed, ticks = drive(ctl_bus)
    finally:
        emulator.stop_requested.set()
        thread.join(WAIT_S)
        emu_bus.shutdown()
        ctl_bus.shutdown()
    assert ticks == n_ticks + 1 and emulator.ack_misses == 0
    return speed


def on_hub(n_ticks: int) -> float:
    with tempfile.TemporaryDirectory() as out, HubProcess() as hub:
        process = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "bridge.processes.emulator",
                "--out",
                out,
                "--minutes",
                str(n_ticks / 60),
                "--log-level",
                "WARNING",
            ],
            env={**os.environ, **bus_environment(hub.url)},
            stdin=subprocess.DEVNULL,
        )
        try:
            with open_bus("remote", hub.url) as bus:
                speed, ticks = drive(bus)
            assert process.wait(WAIT_S) == 0
        finally:
            if process.poll() is None:
                process.kill()
                process.wait()
    assert ticks == n_ticks + 1, (ticks, n_ticks)
    return speed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--ticks", type=int, default=600, help="simulated s (default 600)")
    n = parser.parse_args().ticks
    base = baseline(n)
    virtual = on_virtual(n)
    hub = on_hub(n)
    print(f"lockstep, {n} ticks of 1 s (simulated s per wall s; x real time):")
    print(f"  baseline, transport-free tick  {base:10.0f}")
    print(
        f"  emulator on a virtual bus      {virtual:10.0f}   ratio to baseline {virtual / base:.3f}"
    )
    print(f"  tiva-emulator through a hub    {hub:10.0f}   ratio to baseline {hub / base:.3f}")


if __name__ == "__main__":
    main()
