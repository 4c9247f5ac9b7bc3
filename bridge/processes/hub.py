"""The embedded hub as a process: ``python -m bridge.processes.hub --port P`` and
:class:`HubProcess`, which starts it as a child and waits for its READY line."""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import select
import signal
import subprocess
import sys
import threading
from pathlib import Path
from types import FrameType
from typing import Self

from bridge.hub import (
    DEFAULT_HUB_PORT,
    HUB_HOST,
    READY_TIMEOUT_S,
    STOP_TIMEOUT_S,
    Hub,
    HubStartError,
    Startable,
    hub_url,
    wait_until_accepting,
)
from protocols.session import READY

logger = logging.getLogger(__name__)


class HubProcess(Startable):
    """The hub as a child process, ``python -m bridge.processes.hub --port P``.

    Parameters
    ----------
    port
        TCP port on 127.0.0.1; 0 lets the child pick a free one (read :attr:`port`).
    ready_timeout_s
        How long :meth:`start` waits for the child to accept connections, s.
    log_path
        File for the child's stderr (its log); ``None`` inherits this process's stderr.
    python
        Interpreter to run the child with.
    """

    def __init__(
        self,
        port: int = 0,
        ready_timeout_s: float = READY_TIMEOUT_S,
        log_path: Path | None = None,
        python: str = sys.executable,
    ) -> None:
        if not 0 <= port <= 65535:
            raise ValueError(f"port: {port} is outside 0..65535")
        self._requested_port = port
        self._ready_timeout_s = ready_timeout_s
        self._log_path = log_path
        self._python = python
        self._process: subprocess.Popen[str] | None = None
        self._port: int | None = None

    @property
    def port(self) -> int:
        if self._port is None:
            raise RuntimeError("hub process: not started")
        return self._port

    @property
    def url(self) -> str:
        return hub_url(self.port)

    @property
    def pid(self) -> int:
        if self._process is None:
            raise RuntimeError("hub process: not started")
        return self._process.pid

    @property
    def returncode(self) -> int | None:
        """The child's exit code once it has exited (0 after a clean stop), else ``None``."""
        return None if self._process is None else self._process.poll()

    def start(self) -> Self:
        """Start the child and return once it accepts connections."""
        if self._process is not None:
            return self
        command = [
            self._python,
            "-m",
            "bridge.processes.hub",
            "--port",
            str(self._requested_port),
            "--parent-pid",
            str(os.getpid()),
        ]
        with contextlib.ExitStack() as stack:
            stderr = None
            if self._log_path is not None:
                stderr = stack.enter_context(self._log_path.open("a", encoding="utf-8"))
            self._process = subprocess.Popen(
                command, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=stderr, text=True
            )
        try:
            self._port = self._read_ready_port()
            wait_until_accepting(self._port, HUB_HOST, self._ready_timeout_s, self._process)
        except BaseException:
            self.stop()
            raise
        logger.info("hub process %d: serving %s", self._process.pid, self.url)
        return self

    def _read_ready_port(self) -> int:
        process = self._process
        assert process is not None and process.stdout is not None
        ready, _, _ = select.select([process.stdout], [], [], self._ready_timeout_s)
        line = process.stdout.readline() if ready else ""
        fields = line.split()
        if len(fields) == 2 and fields[0] == READY and fields[1].isdigit():
            return int(fields[1])
        if line == "" and ready:  # end of file: the child is exiting
            with contextlib.suppress(subprocess.TimeoutExpired):
                process.wait(self._ready_timeout_s)
        if process.poll() is not None:
            raise HubStartError(
                f"hub process exited with code {process.returncode} before it was ready "
                f"(port {self._requested_port}; its log is on "
                f"{self._log_path or 'stderr'})"
            )
        raise HubStartError(
            f"hub process: no {READY!r} line within {self._ready_timeout_s} s (got {line!r})"
        )

    def stop(self) -> None:
        """SIGTERM the child and wait for it (SIGKILL after :data:`STOP_TIMEOUT_S`). Idempotent."""
        process = self._process
        if process is None:
            return
        if process.poll() is None:
            process.send_signal(signal.SIGTERM)
            try:
                process.wait(STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                logger.warning("hub process %d: no exit after SIGTERM, killing it", process.pid)
                process.kill()
                process.wait()
        if process.stdout is not None:
            process.stdout.close()


def main(argv: list[str] | None = None) -> int:
    """Run a hub until SIGTERM, SIGINT or the death of ``--parent-pid``."""
    parser = argparse.ArgumentParser(
        prog="python -m bridge.processes.hub",
        description="Embedded CAN hub on 127.0.0.1 (loopback only).",
    )
    parser.add_argument(
        "--port", type=int, default=DEFAULT_HUB_PORT, help="TCP port, 0 = a free one (%(default)s)"
    )
    parser.add_argument(
        "--parent-pid", type=int, default=None, help="exit when this process is gone"
    )
    parser.add_argument("--log-level", default="WARNING", help="logging level (%(default)s)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s hub %(message)s")

    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    try:
        hub = Hub(port=args.port).start()
    except HubStartError as exc:
        print(exc, file=sys.stderr)
        return 1
    try:
        print(f"{READY} {hub.port}", flush=True)
        while not stop.wait(0.2):
            if args.parent_pid is not None and os.getppid() != args.parent_pid:
                logger.warning("hub: parent %d is gone, stopping", args.parent_pid)
                break
    finally:
        hub.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
