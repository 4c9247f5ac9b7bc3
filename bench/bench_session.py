"""Speed of a whole two-process session (``tiva-controller`` + ``tiva-emulator`` through a hub
child process), against the in-process closed loop of the same patient and controller (the
baseline, :func:`tiva_hil.closed_loop.run_closed_loop`), all measured in this run.

- lockstep speed: simulated s per wall s from the arrival of SIM_CLOCK(0) to that of
  SIM_CLOCK(finished) at an observer connection on the hub (process start-up, imports and the
  controller's solver construction excluded), for the PID, the MMPC with our SQP solver and
  the MMPC with IPOPT (``tiva-controller --solver ipopt``, the paper's solver, about 10x
  slower per step); the baseline is ``run_closed_loop`` of the same duration and solver in this
  process (controller built beforehand); each case runs ``--repeat`` times, session and
  baseline in turn, and the medians are compared (one run swings by a quarter on this
  2-core machine);
- CPU time per simulated second of the session's hub, controller and emulator processes over
  the same interval (``/proc/PID/stat``; the session's bus.log logger runs in this process and is
  not counted) against the in-process loop's (``time.process_time``): on a loaded machine the
  wall-clock speeds swing with the other load, CPU time much less;
- real-time decode-to-command latency (PID, ``--mode realtime --speed 10``): per tick, from
  the arrival of the monitor's heartbeat (the tick's last frame, after which the controller
  acts) to that of the controller's heartbeat (sent after its PUMP_CMD frames) at the
  observer; median and p99. Both arrivals pass the hub, so the figure is the controller's
  receive, step and send plus one hub hop. Also from the tick's SIM_CLOCK (its first frame):
  with the tick's frames arriving together, the controller decodes them after the last one.

Clock: time.perf_counter (monotonic). Run: ``.venv/bin/python bench/bench_session.py
[--minutes M]``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

from bridge.bus import open_bus
from bridge.processes.hub import HubProcess
from controllers.registry import make_controller
from patient_emulator.models.spec import DEFAULT_COVARIATES, nominal_spec
from protocols.frames import ClockState, SimClock
from protocols.secoc import authentic_data
from tiva_hil.closed_loop import LoopSettings, run_closed_loop
from tiva_hil.session import PROCESSES_FILE, SessionConfig, run_session

#: the frames the observer asks the hub for (the hub filters, so the others cost nothing)
_OBSERVED = (0x010, 0x730, 0x701)


class Observer:
    """A third connection on the hub: arrival times of SIM_CLOCK and of the two heartbeats.

    It asks the hub for SIM_CLOCK only (``heartbeats``: and the two heartbeats), so that the
    hub does not forward the session's other frames to it as well."""

    def __init__(
        self,
        url: str,
        heartbeats: bool = False,
        pids: Callable[[], dict[str, int]] | None = None,
        t_end_ms: int | None = None,
    ) -> None:
        self.url = url
        self.ids = _OBSERVED if heartbeats else _OBSERVED[:1]
        self.pids = pids
        self.t_end_ms = t_end_ms
        #: CPU time of the processes of ``pids()`` at SIM_CLOCK(0) and at SIM_CLOCK(t_end), s
        self.cpu_start: dict[str, float] = {}
        self.cpu_end: dict[str, float] = {}
        self.clock_start: float | None = None
        self.clock_end: float | None = None
        self.clock_beats: list[float] = []  # SIM_CLOCK from tick 0 on
        self.monitor_beats: list[float] = []
        self.controller_beats: list[float] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> Observer:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()

    def _cpu(self) -> dict[str, float]:
        return {} if self.pids is None else {k: cpu_time_s(p) for k, p in self.pids().items()}

    def _run(self) -> None:
        filters = [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in self.ids]
        with open_bus("remote", self.url, can_filters=filters) as bus:
            while not self._stop.is_set():
                msg = bus.recv(0.1)
                now = time.perf_counter()
                if msg is None:
                    continue
                if msg.arbitration_id == 0x010:
                    # a secured frame (secure profile) carries the classic one: read unverified
                    data = authentic_data(bytes(msg.data)) if msg.is_fd else bytes(msg.data)
                    if data is None:
                        continue
                    clock = SimClock.decode(0x010, data)
                    if self.clock_start is not None or clock.t_ms == 0:
                        self.clock_beats.append(now)
                    if clock.t_ms == 0 and self.clock_start is None:
                        self.clock_start = now
                        self.cpu_start = self._cpu()
                    if clock.t_ms == self.t_end_ms and clock.state is ClockState.RUNNING:
                        self.cpu_end = self._cpu()
                    if clock.state is ClockState.FINISHED:
                        self.clock_end = now
                elif msg.arbitration_id == 0x730 and self.clock_start is not None:
                    self.monitor_beats.append(now)
                elif msg.arbitration_id == 0x701 and self.clock_start is not None:
                    self.controller_beats.append(now)


def cpu_time_s(pid: int) -> float:
    """User + system CPU time of process ``pid`` so far, s (Linux ``/proc/PID/stat``)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def session_speed(
    controller: str, minutes: float, out: Path, solver: str = "sqp", can_profile: str = "secure"
) -> tuple[float, dict[str, float]]:
    """Simulated s per wall s, and CPU s per simulated s of the hub, controller and emulator
    processes between SIM_CLOCK(0) and SIM_CLOCK(t_end)."""
    t_end_ms = round(minutes * 60.0) * 1000
    with HubProcess(port=0, log_path=out / "hub.log") as hub:

        def pids() -> dict[str, int]:
            started = json.loads((out / controller / PROCESSES_FILE).read_text())
            return {
                "hub": hub.pid,
                "controller": started["controller"],
                "emulator": started["emulator"],
            }

        with Observer(hub.url, pids=pids, t_end_ms=t_end_ms) as observer:
            result = run_session(
                SessionConfig(
                    out=out / controller,
                    controller=controller,
                    minutes=minutes,
                    interface="remote",
                    channel=hub.url,
                    controller_args=("--solver", solver),
                    can_profile=can_profile,
                )
            )
    if not result.ok or observer.clock_start is None or observer.clock_end is None:
        raise SystemExit(f"{controller} session failed: see {out / controller}")
    cpu = {k: (observer.cpu_end[k] - v) / (t_end_ms / 1000) for k, v in observer.cpu_start.items()}
    return minutes * 60.0 / (observer.clock_end - observer.clock_start), cpu


def in_process_speed(controller: str, minutes: float, solver: str = "sqp") -> tuple[float, float]:
    """Simulated s per wall s, and CPU s per simulated s, of the in-process loop."""
    spec = nominal_spec(DEFAULT_COVARIATES)
    law = make_controller(controller, spec, solver_method=solver)  # type: ignore[arg-type]
    t0, c0 = time.perf_counter(), time.process_time()
    run_closed_loop(spec, law, LoopSettings(duration_s=minutes * 60.0))
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return minutes * 60.0 / wall, cpu / (minutes * 60.0)


def _following(starts: list[float], ends: list[float]) -> list[float]:
    """For each start, the time to the first end at or after it, s."""
    latencies = []
    later = iter(ends)
    for start in starts:
        for end in later:
            if end >= start:
                latencies.append(end - start)
                break
    return latencies


def real_time_latency_s(minutes: float, out: Path) -> tuple[list[float], list[float]]:
    """Per tick: monitor heartbeat -> controller heartbeat, and SIM_CLOCK -> controller
    heartbeat (the whole tick: the emulator's frames, the controller's step and its frames), s.
    """
    with (
        HubProcess(port=0, log_path=out / "hub-rt.log") as hub,
        Observer(hub.url, heartbeats=True) as observer,
    ):
        result = run_session(
            SessionConfig(
                out=out / "realtime",
                controller="pid",
                minutes=minutes,
                interface="remote",
                channel=hub.url,
                emulator_args=("--mode", "realtime", "--speed", "10"),
            )
        )
    if not result.ok:
        raise SystemExit(f"real-time session failed: see {out / 'realtime'}")
    ticks = [t for t in observer.clock_beats if t <= observer.monitor_beats[-1]]
    return (
        _following(observer.monitor_beats, observer.controller_beats),
        _following(ticks, observer.controller_beats),
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--minutes", type=float, default=10.0, help="session length (10)")
    parser.add_argument(
        "--cases",
        default="pid,mmpc,mmpc-ipopt",
        help="comma-separated controller[-solver] cases (pid,mmpc,mmpc-ipopt)",
    )
    parser.add_argument(
        "--repeat", type=int, default=3, help="runs of each case, session and loop in turn (3)"
    )
    parser.add_argument(
        "--no-latency", action="store_true", help="skip the real-time latency measurement"
    )
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-session-") as tmp:
        out = Path(tmp)
        for case in args.cases.split(","):
            controller, _, solver = case.partition("-")
            runs = []
            for k in range(args.repeat):
                (out / f"{case}-{k}").mkdir()
                runs.append(
                    (
                        session_speed(
                            controller, args.minutes, out / f"{case}-{k}", solver or "sqp"
                        ),
                        in_process_speed(controller, args.minutes, solver or "sqp"),
                    )
                )
            bus = statistics.median(r[0][0] for r in runs)
            base = statistics.median(r[1][0] for r in runs)
            each = ", ".join(f"{r[0][0] / r[1][0]:.3f}" for r in runs)
            print(
                f"{case:10s} lockstep over the hub: {bus:8.1f} x real time; in-process "
                f"loop: {base:8.1f} x real time; ratio session / in-process {bus / base:.3f} "
                f"(medians of {args.repeat}; runs {each})"
            )
            bus_cpu = {k: statistics.median(r[0][1][k] for r in runs) for k in runs[0][0][1]}
            base_cpu = statistics.median(r[1][1] for r in runs)
            parts = ", ".join(f"{k} {v * 1e3:.3f}" for k, v in bus_cpu.items())
            total = sum(bus_cpu.values())
            print(
                f"           CPU per simulated s: session {total * 1e3:.3f} ms ({parts}); "
                f"in-process {base_cpu * 1e3:.3f} ms; ratio {total / base_cpu:.2f}"
            )
        if args.no_latency:
            return
        from_heartbeat, from_clock = real_time_latency_s(min(args.minutes, 1.0), out)
        for name, latencies in (
            ("monitor heartbeat", from_heartbeat),
            ("SIM_CLOCK", from_clock),
        ):
            q = statistics.quantiles(latencies, n=100)
            print(
                f"real time (PID, speed 10): {name} -> controller heartbeat over "
                f"{len(latencies)} ticks: median {statistics.median(latencies) * 1e3:.2f} ms, "
                f"p99 {q[98] * 1e3:.2f} ms"
            )


if __name__ == "__main__":
    main()
