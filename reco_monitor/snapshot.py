"""Screenshots of a replay's recording in Rerun's own web viewer: a check of what an engineer actually sees.

The .rrd is served by ``rerun --serve-web`` on free loopback ports (:class:`~reco_monitor.rerun_server.RerunServer`),
opened in headless Chromium (Debian's ``chromium`` binary, driven by Playwright's Python package; software
rendering through SwiftShader, so no GPU and no display are needed), and one PNG is saved per tab of the layout
(:func:`reco_monitor.rerun_log.tab_names`). Each tab is shown by sending the viewer, over the server's gRPC
proxy, the same layout with that tab active (:func:`reco_monitor.rerun_log.build_blueprint`, rebuilt from the
cameras and calibrations stored in the recording).

The viewer (egui) repaints only on input: after loading and after each layout change the mouse is moved over
the page, so that lazily laid-out rows (the events list) are drawn before the screenshot.
"""

from __future__ import annotations

import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["SnapshotConfig", "SnapshotError", "find_chromium", "recording_layout", "snapshot"]

#: Chromium binaries looked for on PATH, in this order.
CHROMIUM_NAMES: tuple[str, ...] = ("chromium", "chromium-browser", "google-chrome", "chrome")
#: Chromium flags: no sandbox (root in containers), WebGL on the CPU (SwiftShader).
CHROMIUM_ARGS: tuple[str, ...] = ("--no-sandbox", "--enable-unsafe-swiftshader", "--use-angle=swiftshader",
                                  "--ignore-gpu-blocklist")

#: The viewer has loaded when the page is unchanged over this many checks this far apart (seconds).
STABLE_CHECKS, STABLE_EVERY_S = 2, 3.0


class SnapshotError(RuntimeError):
    """No screenshot could be taken; the message says why (no browser, no Playwright, the viewer did not load)."""


@dataclass
class SnapshotConfig:
    """width, height: the browser window (px). load_s: time given to the viewer to load the recording after
    its canvas appears; tab_s: after each layout change (seconds; the software renderer on two shared cores
    needs several). page_timeout_s: for the page, its canvas and each screenshot. chromium: the browser binary
    (None: PATH)."""

    width: int = 1600
    height: int = 1000
    load_s: float = 15.0
    tab_s: float = 6.0
    page_timeout_s: float = 180.0
    chromium: str | None = None


def find_chromium(path: str | None = None) -> str | None:
    """The Chromium binary: ``path`` if given and present, else the first of :data:`CHROMIUM_NAMES` on PATH."""
    if path is not None:
        return path if Path(path).is_file() else None
    for name in CHROMIUM_NAMES:
        found = shutil.which(name)
        if found:
            return found
    return None


def recording_layout(rrd: str | Path) -> tuple[str, str, dict]:
    """Application id, recording id and per camera (the entity-path part) its :class:`CameraGeometry`, read
    from the recording: cameras are the ``/cameras/{c}`` entities, geometry from ``/world/{c}``'s static
    Pinhole resolution and Transform3D."""
    from rerun.chunk import RrdReader

    from reco_monitor.rerun_log import CameraGeometry

    reader = RrdReader(str(rrd))
    recordings = reader.recordings()
    if not recordings:
        raise SnapshotError(f"{rrd} holds no recording")
    app_id, rec_id = recordings[0].application_id, recordings[0].recording_id
    cameras: list[str] = []
    static: dict[str, dict] = {}
    for chunk in reader.stream():
        parts = chunk.entity_path.strip("/").split("/")
        if len(parts) >= 2 and parts[0] == "cameras" and parts[1] not in cameras:
            cameras.append(parts[1])
        if chunk.is_static and len(parts) == 2 and parts[0] == "world":
            batch = chunk.to_record_batch()
            for column in ("Pinhole:resolution", "Transform3D:translation", "Transform3D:mat3x3"):
                if column in batch.schema.names:
                    value = batch.column(column).to_pylist()[-1]
                    static.setdefault(parts[1], {})[column] = value[0] if value else None
    geometry = {}
    for cam in cameras:
        s = static.get(cam, {})
        res, t, m = s.get("Pinhole:resolution"), s.get("Transform3D:translation"), s.get("Transform3D:mat3x3")
        if res is None or t is None or m is None:
            continue
        rot = np.asarray(m, dtype=np.float64).reshape(3, 3, order="F")  # Rerun stores 3x3 column-major
        geometry[cam] = CameraGeometry((int(res[0]), int(res[1])), tuple(float(v) for v in t), tuple(rot[:, 2]))
    return app_id, rec_id, {"cameras": cameras, "geometry": geometry}


def _wake(page, config: SnapshotConfig) -> None:
    """Move the mouse across the page (egui repaints on input) and leave it in a corner off the views."""
    for x in np.linspace(10, config.width - 10, 8):
        page.mouse.move(float(x), config.height / 2)
    page.wait_for_timeout(1000)
    page.mouse.move(config.width - 2, config.height - 2)
    page.wait_for_timeout(1000)


def _wait_loaded(page, config: SnapshotConfig) -> None:
    """Wait until the viewer has taken in the whole recording: the page stops changing (it follows the data as
    it arrives) over :data:`STABLE_CHECKS` checks :data:`STABLE_EVERY_S` apart, after at least ``load_s``
    seconds and at most ``page_timeout_s``."""
    page.wait_for_timeout(config.load_s * 1000)
    deadline = time.monotonic() + config.page_timeout_s
    last, same = None, 0
    while time.monotonic() < deadline and same < STABLE_CHECKS:
        shot = page.screenshot()
        same = same + 1 if shot == last else 0
        last = shot
        page.wait_for_timeout(STABLE_EVERY_S * 1000)


def snapshot(rrd: str | Path, out_dir: str | Path, config: SnapshotConfig | None = None,
             tabs: list[str] | None = None) -> list[Path]:
    """Save one PNG per tab of the recording's layout (``{index:02d}-{tab}.png`` in ``out_dir``) as Rerun's web
    viewer draws it; ``tabs``: only these (names from :func:`reco_monitor.rerun_log.tab_names`). Returns the
    paths written. Raises :class:`SnapshotError` without Chromium, Playwright or a viewer that loads."""
    import rerun as rr

    from reco_monitor.names import safe_file_name
    from reco_monitor.rerun_log import build_blueprint, tab_names
    from reco_monitor.rerun_server import RerunServer, RerunServerConfig, RerunServerError

    config = config or SnapshotConfig()
    rrd = Path(rrd)
    if not rrd.is_file():
        raise SnapshotError(f"no recording at {rrd}")
    browser_path = find_chromium(config.chromium)
    if browser_path is None:
        raise SnapshotError("no Chromium found (install Debian's `chromium` package)")
    try:
        from playwright.sync_api import Error as PlaywrightError
        from playwright.sync_api import sync_playwright
    except ImportError as exc:
        raise SnapshotError("Playwright's Python package is missing (`pip install playwright`; its own browser "
                            "download is not needed)") from exc
    app_id, rec_id, layout = recording_layout(rrd)
    cameras = layout["cameras"]
    names = tab_names(cameras)
    wanted = [t for t in names if tabs is None or t in tabs]
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    try:
        server = RerunServer(RerunServerConfig(grpc_port=0, web_port=0, inputs=(str(rrd),))).start()
    except RerunServerError as exc:
        raise SnapshotError(f"could not serve {rrd}: {exc}") from exc
    stream = rr.RecordingStream(app_id, recording_id=rec_id)
    try:
        stream.connect_grpc(server.grpc_url)
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=browser_path, headless=True, args=list(CHROMIUM_ARGS))
            try:
                page = browser.new_page(viewport={"width": config.width, "height": config.height})
                # the software renderer on shared cores can take longer than Playwright's 30 s default, for every
                # call: the stability check's screenshots as much as the saved ones
                page.set_default_timeout(config.page_timeout_s * 1000)
                page.goto(server.viewer_url)
                page.wait_for_selector("canvas")
                _wait_loaded(page, config)
                for tab in wanted:
                    stream.send_blueprint(build_blueprint(cameras, layout["geometry"], active_tab=tab),
                                          make_active=True)
                    stream.flush()
                    page.wait_for_timeout(config.tab_s * 1000)
                    _wake(page, config)
                    path = out_dir / f"{names.index(tab):02d}-{safe_file_name(tab)}.png"
                    page.screenshot(path=str(path))
                    written.append(path)
            except PlaywrightError as exc:
                raise SnapshotError(f"the web viewer did not load in Chromium: {exc}") from exc
            finally:
                browser.close()
    finally:
        stream.disconnect()
        time.sleep(0.2)
        server.stop()
    return written
