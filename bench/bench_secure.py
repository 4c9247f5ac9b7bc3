"""What the secure profile (PROTOCOL.md section 9) costs, against classic CAN in the same run.

- per frame: securing a PUMP_CMD (AES-128-CMAC of 20 bytes, ``protocols.secoc.SecOcSender``) and
  verifying it (``SecOcReceiver``), in microseconds, beside the baseline of what every frame
  already costs: its E2E stamp and encoding (``E2ECounter.stamp`` + ``encode``) and its E2E
  check (``E2EReceiver.check``); ``N_FRAMES`` frames each, best of ``REPEAT``;
- per session: the lockstep speed (simulated s per wall s) of a two-process session over a hub,
  ``--profile secure`` against ``classic``, the same patient and controller, ``--repeat`` runs
  each in turn (medians), and the CPU time per simulated s of the hub, controller and emulator
  processes (``/proc``; the session's own bus log, which verifies every frame too under the
  secure profile, runs in this process and is not counted). Goal: at most 10 % slower.

Clock: time.perf_counter (monotonic), CPU time beside it. Run: ``.venv/bin/python
bench/bench_secure.py [--minutes M] [--repeat N] [--cases pid,mmpc]``.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_session import session_speed

from protocols.e2e_p11 import E2ECounter, E2EReceiver
from protocols.frames import PumpCmd
from protocols.secoc import SecOcKey, SecOcReceiver, SecOcSender

N_FRAMES = 20_000
REPEAT = 5


def per_frame_us(work: Callable[[int], None]) -> float:
    best = float("inf")
    for _ in range(REPEAT):
        start = time.perf_counter()
        work(N_FRAMES)
        best = min(best, time.perf_counter() - start)
    return best / N_FRAMES * 1e6


def frame_costs() -> None:
    frame = PumpCmd.set_rate(0x21, 7, 12_500)

    def e2e_send(n: int) -> None:
        counter = E2ECounter()
        for _ in range(n):
            counter.stamp(frame).encode()

    stamped = E2ECounter()
    e2e_frames = [stamped.stamp(frame).encode() for _ in range(N_FRAMES)]

    def e2e_receive(n: int) -> None:
        receiver = E2EReceiver(0x221)
        for data in e2e_frames[:n]:
            receiver.check(data)

    key = SecOcKey(bytes(range(16)))
    data = e2e_frames[0]

    def secure(n: int) -> None:
        sender = SecOcSender(key)
        for _ in range(n):
            sender.secure(0x221, data)

    sender = SecOcSender(key)
    secured = [sender.secure(0x221, data) for _ in range(N_FRAMES)]

    def verify(n: int) -> None:
        receiver = SecOcReceiver(key)
        for frame_bytes in secured[:n]:
            receiver.verify(0x221, frame_bytes)

    e2e_tx, e2e_rx = per_frame_us(e2e_send), per_frame_us(e2e_receive)
    mac_tx, mac_rx = per_frame_us(secure), per_frame_us(verify)
    print(f"bench_secure: per frame, best of {REPEAT} x {N_FRAMES} PUMP_CMD frames")
    print(
        f"  send:    secure (CMAC) {mac_tx:6.2f} us; baseline E2E stamp + encode {e2e_tx:6.2f} us "
        f"(ratio {mac_tx / e2e_tx:.2f})"
    )
    print(
        f"  receive: verify (CMAC) {mac_rx:6.2f} us; baseline E2E check         {e2e_rx:6.2f} us "
        f"(ratio {mac_rx / e2e_rx:.2f})"
    )


def session_costs(cases: list[str], minutes: float, repeat: int) -> None:
    with tempfile.TemporaryDirectory(prefix="bench-secure-") as tmp:
        out = Path(tmp)
        for case in cases:
            runs: dict[str, list[tuple[float, dict[str, float]]]] = {"classic": [], "secure": []}
            for k in range(repeat):
                for profile in ("classic", "secure"):
                    folder = out / f"{case}-{profile}-{k}"
                    folder.mkdir()
                    runs[profile].append(session_speed(case, minutes, folder, can_profile=profile))
            speed = {p: statistics.median(r[0] for r in rs) for p, rs in runs.items()}
            cpu = {p: statistics.median(sum(r[1].values()) for r in rs) for p, rs in runs.items()}
            each = ", ".join(
                f"{s[0] / c[0]:.3f}" for s, c in zip(runs["secure"], runs["classic"], strict=True)
            )
            print(
                f"  {case:5s} {minutes:g}-min lockstep session over a hub: secure "
                f"{speed['secure']:7.1f} x real time, classic {speed['classic']:7.1f} x; "
                f"speed ratio secure / classic {speed['secure'] / speed['classic']:.3f} "
                f"(medians of {repeat}; runs {each})"
            )
            print(
                f"        CPU per simulated s (hub + controller + emulator): secure "
                f"{cpu['secure'] * 1e3:.3f} ms, classic {cpu['classic'] * 1e3:.3f} ms; ratio "
                f"{cpu['secure'] / cpu['classic']:.3f}"
            )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--minutes", type=float, default=10.0, help="session length (10)")
    parser.add_argument("--repeat", type=int, default=3, help="runs of each profile (3)")
    parser.add_argument("--cases", default="pid,mmpc", help="controllers (pid,mmpc)")
    args = parser.parse_args()
    frame_costs()
    print(f"bench_secure: sessions, secure against classic in turn, {args.repeat} runs each")
    session_costs(args.cases.split(","), args.minutes, args.repeat)


if __name__ == "__main__":
    main()
