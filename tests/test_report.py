"""`reco-monitor report`: one self-contained HTML page of a run or a fleet, and the terminal tables naming their log.

Fixtures are the project's own: two short simulated logs (320x180, 5 fps) replayed with the tiny untrained
model. What is protected: the page references nothing over the network and holds every camera's section with
its verdict; a fleet page's table is worst first and every camera has a history (from history.csv when the
fleet keeps one); a log that is gone is said, not a failure; folders that are neither a run nor a fleet are a
one-line error; and the page opens in headless Chromium with the network blocked, every section visible and
every image decoded (skipped where Chromium or Playwright is missing).
"""

from __future__ import annotations

import json
import re
import shutil

import pandas as pd
import pytest
from click.testing import CliRunner

from reco_monitor.cli import _print_fleet, _print_summary, main
from reco_monitor.fleet import SUMMARY_CSV, run_fleet
from reco_monitor.monitor import MonitorOptions
from reco_monitor.outputs import replay_to_dir
from reco_monitor.replay import ReplayOptions, load_replay_model
from reco_monitor.report import HISTORY_FILE, ReportError, build_report, write_report
from reco_monitor.scenario import parse_scenario
from reco_monitor.simulate import simulate
from reco_monitor.snapshot import CHROMIUM_ARGS, find_chromium
from scenarios import FLEET_TWO_CAMERAS, yaw_step


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    """alpha.mcap (cam0 ramps in pitch, cam1 still) and beta.mcap (one camera, a yaw step), 4 s each."""
    folder = tmp_path_factory.mktemp("report_logs")
    simulate(parse_scenario(FLEET_TWO_CAMERAS, "alpha.toml"), folder / "alpha.mcap", jpeg_quality=70)
    simulate(parse_scenario(yaw_step(4, 1.5, (320, 180)), "beta.toml"), folder / "beta.mcap", jpeg_quality=70)
    return folder


@pytest.fixture(scope="module")
def run_dir(tiny_checkpoint, logs, tmp_path_factory):
    out = tmp_path_factory.mktemp("report_run") / "alpha"
    model = load_replay_model(tiny_checkpoint, threads=1)
    replay_to_dir(logs / "alpha.mcap", out, model, MonitorOptions(ReplayOptions()))
    return out


@pytest.fixture(scope="module")
def run_html(run_dir):
    return build_report(run_dir)


def _no_network_references(text: str) -> None:
    assert not re.search(r"""(src|href)\s*=\s*["']?\s*(https?:)?//""", text, re.I)
    assert not re.search(r"""url\(\s*["']?\s*(https?:)?//""", text, re.I)
    assert "@import" not in text
    for src in re.findall(r"""<img[^>]*\ssrc="([^"]*)\"""", text):
        assert src.startswith("data:image/")


def test_run_report_is_self_contained_with_each_camera_and_verdict(run_dir, run_html):
    _no_network_references(run_html)
    summary = json.loads((run_dir / "summary.json").read_text())
    for camera, cam in summary["cameras"].items():
        section = re.search(rf'<section class="camera"[^>]*data-camera="{camera}"[^>]*data-verdict="([a-z]+)"',
                            run_html)
        assert section and section.group(1) == cam["verdict"]
    assert set(summary["cameras"]) == {"cam0", "cam1"}
    # per camera: calibration check, offsets, BEV maps and the frame (the log is still there)
    assert run_html.count("Calibration check") == 2 and run_html.count('class="frame"') == 2
    assert run_html.count("BEV displacement maps of") == 2 and run_html.count("offsets of cam") == 2
    assert "is not there any more" not in run_html


def test_a_run_whose_log_is_gone_says_so(run_dir, tmp_path):
    moved = tmp_path / "moved"
    shutil.copytree(run_dir, moved)
    summary = json.loads((moved / "summary.json").read_text())
    summary["log"] = str(tmp_path / "gone" / "alpha.mcap")
    (moved / "summary.json").write_text(json.dumps(summary))
    text = build_report(moved)
    assert "is not there any more" in text and 'class="frame"' not in text
    assert text.count('<section class="camera"') == 2  # the rest of each section is still there


def test_folders_that_are_neither_run_nor_fleet_are_one_line_errors(run_dir, tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ReportError, match="neither a run .no summary.json. nor a fleet output"):
        build_report(empty)
    result = CliRunner().invoke(main, ["report", str(empty), "-o", str(tmp_path / "r.html")])
    assert result.exit_code == 1 and str(empty) in result.output and "summary.json" in result.output
    assert "Traceback" not in result.output and len(result.output.strip().splitlines()) == 1
    broken = tmp_path / "broken"
    shutil.copytree(run_dir, broken)
    (broken / "estimates.parquet").unlink()
    result = CliRunner().invoke(main, ["report", str(broken), "-o", str(tmp_path / "r.html")])
    assert result.exit_code == 1 and "estimates.parquet" in result.output and str(broken) in result.output
    unfinished = tmp_path / "unfinished"
    unfinished.mkdir()
    (unfinished / "INCOMPLETE.json").write_text("{}")
    with pytest.raises(ReportError, match="unfinished run"):
        build_report(unfinished)
    missing = CliRunner().invoke(main, ["report", str(tmp_path / "nope")])
    assert missing.exit_code == 1 and "no such folder" in missing.output


def test_cli_report_writes_the_file(run_dir, tmp_path):
    out = tmp_path / "sub" / "report.html"
    result = CliRunner().invoke(main, ["report", str(run_dir), "-o", str(out)])
    assert result.exit_code == 0, result.output
    assert f"wrote {out}" in result.output and out.read_text().startswith("<!DOCTYPE html>")


def test_replay_table_starts_with_its_log_and_cameras(run_dir, capsys):
    _print_summary(json.loads((run_dir / "summary.json").read_text()))
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == "== log alpha.mcap: cameras cam0, cam1 =="
    assert lines[1].startswith("camera ") and lines[2].startswith("cam0")


# ----------------------------------------------------------------------------- fleets


@pytest.fixture(scope="module")
def fleet_dir(tiny_checkpoint, logs, tmp_path_factory):
    out = tmp_path_factory.mktemp("report_fleet") / "fleet"
    (logs / "broken.mcap").write_bytes(b"\x89MCAP0\r\n not a log" * 10)  # a failed job: an error row
    run_fleet([logs / "alpha.mcap", logs / "beta.mcap", logs / "broken.mcap"], out, tiny_checkpoint, workers=1,
              rerun=False)
    return out


@pytest.mark.slow
def test_fleet_report_table_worst_first_and_a_history_per_camera(fleet_dir):
    table = pd.read_csv(fleet_dir / SUMMARY_CSV)
    text = build_report(fleet_dir)
    _no_network_references(text)
    body = text[text.index('id="fleet-table"'):text.index("</table>", text.index('id="fleet-table"'))]
    rows = re.findall(r'<tr data-camera="([^"]+)" data-log="([^"]+)">', body)
    assert sorted(rows) == sorted(zip(table["camera"].fillna("-"), table["log"]))
    assert len(table) == 4 and ("-", "broken") in rows
    order = ("miscalibrated", "drift", "error", "jitter", "unknown", "healthy")
    verdicts = re.findall(r'<td data-sort="(\d+)"><span class="verdict"', body)
    assert [int(v) for v in verdicts] == sorted(int(v) for v in verdicts)
    assert len(verdicts) == len(table) and set(table["verdict"].dropna()) <= set(order)
    for camera in set(table["camera"].dropna()):  # cam0 of alpha and cam0 of beta share one history
        assert re.search(rf'<section class="history" id="history-\d+" data-camera="{camera}">', text)
    assert text.count('<section class="history"') == table["camera"].nunique()
    assert text.count('<section class="camera"') == len(table) - 1  # not the failed job's
    assert "broken.mcap" in text
    # the fleet keeps its history table (an export of its registry), and the histories come from it
    assert (fleet_dir / HISTORY_FILE).is_file()
    assert f"from {HISTORY_FILE}" in text and "no history.csv" not in text
    saved = (fleet_dir / HISTORY_FILE).read_bytes()
    (fleet_dir / HISTORY_FILE).unlink()
    try:  # a fleet folder without one (an older fleet): the levels the runs settled on
        without_history = build_report(fleet_dir)
    finally:
        (fleet_dir / HISTORY_FILE).write_bytes(saved)
    assert "no history.csv in the fleet folder" in without_history
    assert without_history.count('<section class="history"') == table["camera"].nunique()


@pytest.mark.slow
def test_fleet_table_starts_with_its_logs(fleet_dir, capsys):
    _print_fleet(pd.read_parquet(fleet_dir / "fleet_summary.parquet"))
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == "== fleet: 3 camera(s) of 3 log(s): alpha.mcap, beta.mcap, broken.mcap =="
    assert lines[1].startswith("camera ")


# ----------------------------------------------------------------------------- in a real browser


def _browser():
    if find_chromium() is None:
        pytest.skip("no Chromium on PATH (apt-get install chromium)")
    return pytest.importorskip("playwright.sync_api", reason="Playwright's Python package is not installed")


def _open_offline(html_path, check):
    """Open ``html_path`` in headless Chromium with every non-file request aborted; ``check(page)``; returns the
    URLs that were blocked."""
    sync_api = _browser()
    blocked: list[str] = []

    def route(r):
        if r.request.url.startswith(("file:", "data:")):
            r.continue_()
        else:
            blocked.append(r.request.url)
            r.abort()

    with sync_api.sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=find_chromium(), headless=True, args=list(CHROMIUM_ARGS))
        try:
            context = browser.new_context(offline=True, viewport={"width": 1200, "height": 900})
            context.route("**/*", route)
            page = context.new_page()
            page.goto(html_path.as_uri(), wait_until="load")
            check(page)
        finally:
            browser.close()
    return blocked


def _images_loaded(page) -> None:
    images = page.eval_on_selector_all("img", "els => els.map(e => [e.complete, e.naturalWidth, e.alt])")
    assert images and all(done and width > 0 for done, width, _ in images), images


def test_run_report_opens_offline_in_headless_chromium(run_html, tmp_path):
    path = tmp_path / "report.html"
    path.write_text(run_html)

    def check(page):
        for camera in ("cam0", "cam1"):
            section = page.locator(f'section.camera[data-camera="{camera}"]')
            assert section.count() == 1
            section.scroll_into_view_if_needed()
            assert section.is_visible() and section.locator(".verdict").first.is_visible()
        _images_loaded(page)

    assert _open_offline(path, check) == []


@pytest.mark.slow
def test_fleet_report_opens_offline_and_sorts(fleet_dir, tmp_path):
    path = write_report(fleet_dir, tmp_path / "fleet.html")

    def check(page):
        rows = lambda: page.eval_on_selector_all("#fleet-table tbody tr", "rs => rs.map(r => r.dataset.camera)")
        first = rows()
        assert len(first) == 4
        page.click("#fleet-table th:nth-child(1)")  # by camera, ascending
        assert rows() == sorted(first)
        page.click("#fleet-table th:nth-child(1)")
        assert rows() == sorted(first, reverse=True)
        for section in page.locator("section.camera").all():
            section.scroll_into_view_if_needed()
            assert section.is_visible()
        assert page.locator("section.history").count() == len(set(first) - {"-"})
        _images_loaded(page)

    assert _open_offline(path, check) == []
