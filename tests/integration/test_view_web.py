"""``tiva-hil view --web SESSION``: rerun's web viewer on a real recorded session, in a browser.

A real 1-min PID session (``tiva-hil run``) is served by ``tiva-hil view --web`` as a subprocess:
both servers listen on 127.0.0.1 and nowhere else, the HTTP server serves the viewer and none of
the session's files, and SIGINT (Ctrl-C) stops them without a traceback. Then Debian's Chromium,
headless through playwright, opens the printed URL with ``&renderer=webgl`` (software WebGL:
there is no GPU): the viewer's own handle (``WebHandle``, captured when the page creates it)
hands back the active recording and blueprint as RRD bytes, read with rerun's reader. The
recording must hold the emulator's and the controller's streams (the two files, one recording),
the blueprint the tabs of :func:`bridge.recording.default_blueprint`, and the renderer must be
WebGL; a screenshot goes to the test's folder.
"""

from __future__ import annotations

import base64
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from urllib.error import HTTPError
from urllib.parse import parse_qs, urlparse
from urllib.request import urlopen

import psutil
import pytest
from rerun.chunk import RrdReader

from bridge.recording import APPLICATION_ID, Paths
from tests.conftest import require

try:
    from playwright.sync_api import sync_playwright
except ImportError:  # the browser test fails under CI=true, skips elsewhere
    sync_playwright = None

CHROMIUM = Path("/usr/bin/chromium")
RUN_TIMEOUT_S = 180.0  # liveness bounds, not speed requirements
START_TIMEOUT_S = 120.0
#: flags for WebGL without a GPU: ANGLE on SwiftShader (software)
CHROMIUM_ARGS = ("--use-gl=angle", "--use-angle=swiftshader", "--enable-unsafe-swiftshader")
#: the page creates the viewer's WebHandle; keep it on window to ask it what it shows
CAPTURE_HANDLE = """
(() => {
  const timer = setInterval(() => {
    if (typeof wasm_bindgen === "undefined" || !wasm_bindgen.WebHandle) return;
    clearInterval(timer);
    const Original = wasm_bindgen.WebHandle;
    wasm_bindgen.WebHandle = class extends Original {
      constructor(options) { super(options); window.__rerunHandle = this; }
    };
  }, 1);
})();
"""


def _base64_of(expression: str) -> str:
    """JS: the base64 of the Uint8Array ``expression`` evaluates to, or "" if it throws."""
    return f"""(() => {{
      let bytes;
      try {{ bytes = {expression}; }} catch (e) {{ return ""; }}
      let s = "";
      for (let i = 0; i < bytes.length; i += 0x8000)
        s += String.fromCharCode.apply(null, bytes.subarray(i, i + 0x8000));
      return btoa(s);
    }})()"""


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("web") / "session"
    command = [sys.executable, "-m", "tiva_hil.cli", "run", "--controller", "pid"]
    command += ["--minutes", "1", "--out", str(out), "--no-progress"]
    done = subprocess.run(
        command, capture_output=True, text=True, timeout=RUN_TIMEOUT_S, check=False
    )
    assert done.returncode == 0, done.stderr
    assert (out / "emulator.rrd").is_file() and (out / "controller.rrd").is_file()
    return out


class _Served:
    def __init__(self, process: subprocess.Popen[str], banner: str, url: str) -> None:
        self.process, self.banner, self.url = process, banner, url


@pytest.fixture
def served(session: Path) -> Iterator[_Served]:
    """``tiva-hil view --web SESSION`` running, its URL printed; stopped with SIGINT after."""
    process = subprocess.Popen(
        [sys.executable, "-m", "tiva_hil.cli", "view", "--web", str(session)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "CI": "1"},  # rerun's analytics stay off
    )
    try:
        assert process.stdout is not None
        lines = [process.stdout.readline() for _ in range(2)]
        url = lines[1].strip()
        assert url.startswith("http://"), lines
        yield _Served(process, lines[0], url)
    finally:
        if process.poll() is None:
            process.send_signal(signal.SIGINT)
            try:
                process.wait(timeout=30)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()


def _servers(process: subprocess.Popen[str]) -> list[psutil.Process]:
    return psutil.Process(process.pid).children(recursive=True)


def test_web_serves_on_loopback_only_and_stops_on_ctrl_c(served: _Served, session: Path) -> None:
    url = urlparse(served.url)
    assert url.hostname == "127.0.0.1"
    (grpc,) = parse_qs(url.query)["url"]
    grpc_url = urlparse(grpc)
    assert (grpc_url.scheme, grpc_url.hostname, grpc_url.path) == (
        "rerun+http",
        "127.0.0.1",
        "/proxy",
    )
    assert "127.0.0.1 only" in served.banner
    children = _servers(served.process)
    assert children, "no server process"
    listening = {
        (c.laddr.ip, c.laddr.port)
        for child in children
        for c in child.net_connections(kind="inet")
        if c.status == psutil.CONN_LISTEN
    }
    # exactly the two printed ports, both on 127.0.0.1: nothing on 0.0.0.0 or ::
    assert listening == {("127.0.0.1", url.port), ("127.0.0.1", grpc_url.port)}
    with urlopen(f"http://127.0.0.1:{url.port}/", timeout=30) as page:
        assert page.status == 200 and b"Rerun" in page.read()
    # the viewer's assets only: no file of the session folder is served
    for name in ("emulator.rrd", "controller.rrd", "bus.log", "session.json", session.name):
        with pytest.raises(HTTPError) as missing:
            urlopen(f"http://127.0.0.1:{url.port}/{name}", timeout=30)
        assert missing.value.code == 404, name
    served.process.send_signal(signal.SIGINT)
    _, stderr = served.process.communicate(timeout=60)
    assert served.process.returncode == 0, stderr
    assert "Traceback" not in stderr and "stopped" in stderr
    assert not any(c.is_running() and c.status() != psutil.STATUS_ZOMBIE for c in children)


def _rrd(tmp_path: Path, name: str, data: str) -> RrdReader:
    path = tmp_path / name
    path.write_bytes(base64.b64decode(data))
    return RrdReader(path)


def test_the_browser_shows_the_session_with_its_blueprint(
    served: _Served, session: Path, tmp_path: Path
) -> None:
    require(sync_playwright is not None, "playwright", "pip install -e '.[dev]'")
    require(CHROMIUM.is_file(), f"Debian's Chromium ({CHROMIUM})", "apt-get install chromium")
    assert sync_playwright is not None

    console: list[str] = []
    with sync_playwright() as pw:
        browser = pw.chromium.launch(
            executable_path=str(CHROMIUM), headless=True, args=list(CHROMIUM_ARGS)
        )
        try:
            page = browser.new_page(viewport={"width": 1600, "height": 1000})
            page.on("console", lambda message: console.append(message.text))
            page.add_init_script(CAPTURE_HANDLE)
            page.goto(served.url + "&renderer=webgl")
            page.wait_for_function(
                "() => window.__rerunHandle !== undefined", timeout=START_TIMEOUT_S * 1e3
            )
            # the recording streams in: wait until every entity of both files is there
            wanted = {
                chunk.entity_path
                for name in ("emulator.rrd", "controller.rrd")
                for chunk in RrdReader(session / name).stream()
            }
            assert {"/" + Paths.BIS_TRUE, "/" + Paths.BIS_MEASURED} <= wanted
            entities: set[str] = set()
            deadline = time.monotonic() + START_TIMEOUT_S
            while not wanted <= entities and time.monotonic() < deadline:
                data = page.evaluate(_base64_of("window.__rerunHandle.save_recording()"))
                reader = _rrd(tmp_path, "shown.rrd", data) if data else None
                if reader is not None and reader.recordings():  # none before the first chunk
                    entities = {c.entity_path for c in reader.stream()}
                time.sleep(0.5)
            blueprint_data = page.evaluate(_base64_of("window.__rerunHandle.save_blueprint()"))
            page.screenshot(path=str(tmp_path / "viewer.png"))
        finally:
            browser.close()
    assert wanted <= entities, sorted(entities)
    reader = _rrd(tmp_path, "blueprint.rrd", blueprint_data)
    (store,) = reader.blueprints()
    assert store.application_id == APPLICATION_ID
    containers: set[str] = set()
    for chunk in reader.stream(store=store):
        batch = chunk.to_record_batch()
        if "ContainerBlueprint:display_name" in batch.schema.names:
            for row in batch.column("ContainerBlueprint:display_name").to_pylist():
                containers.update(row or [])
    assert {"Clinician", "Control engineer", "Devices"} <= containers, containers
    # rendered with WebGL (wgpu's GL backend), not WebGPU
    assert any("backend: Gl" in line for line in console), console[:20]
    assert (tmp_path / "viewer.png").stat().st_size > 0
