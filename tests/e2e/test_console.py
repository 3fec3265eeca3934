"""The operator console in a real browser (Debian's chromium through Playwright) against the real
server on free ports: start a run and watch it live, review and approve a scan, click-prompt a
mask, watch the reconstruction job finish, download the asset and load its URDF in MuJoCo; and
without the event stream the page falls back to polling.

One server and one page are shared; the tests run in file order (the scan -> job -> asset flow
runs once). Screenshots go to ``artifacts/e2e/``.
"""

from __future__ import annotations

import io
import zipfile
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from PIL import Image
from scipy import ndimage

from tests.e2e.conftest import ConsoleServer, require_browser, screenshot

require_browser()

from playwright.sync_api import expect  # noqa: E402  (after the skip above)

pytestmark = pytest.mark.browser

MASK_RGBA = (30, 144, 255, 120)
"""The overlay colour of app.js (previewMask)."""
GREEN, RED = (34, 197, 94), (239, 68, 68)
"""Positive / negative dots (app.js draw)."""

RECORD_PHASES = """() => {
  window.__phases = [];
  const node = document.getElementById("cell-phase");
  new MutationObserver(() => window.__phases.push(node.textContent))
    .observe(node, { childList: true, characterData: true, subtree: true });
}"""

RECORD_PROGRESS = """() => {
  window.__progress = [];
  new MutationObserver((ms) => {
    for (const m of ms) {
      if (m.target.tagName === "PROGRESS") window.__progress.push([m.target.dataset.testid, m.target.value]);
    }
  }).observe(document.getElementById("job-rows"), { subtree: true, attributes: true, attributeFilter: ["value"] });
}"""


def _by(page: Any, testid: str) -> Any:
    return page.get_by_test_id(testid)


def _canvas_rgb(page: Any, u: int, v: int) -> np.ndarray:
    px = page.evaluate(
        "([u, v]) => Array.from(document.getElementById('prompt-canvas').getContext('2d')"
        ".getImageData(u, v, 1, 1).data)",
        [u, v],
    )
    return np.array(px[:3], float)


def _png(path: Path) -> np.ndarray:
    return np.asarray(Image.open(path))


def _prompt_pixels(capture: Path) -> tuple[tuple[int, int], list[tuple[int, int]]]:
    """Frame 0: a pixel well inside the box with a valid depth reading (uint16 mm), nearest the
    image centre, and two background pixels (valid depth, far from the box and the gripper)."""
    depth = _png(capture / "depth" / "000000.png")
    obj = _png(capture / "ground_truth" / "masks" / "000000.png") > 0
    grip = _png(capture / "ground_truth" / "gripper_masks" / "000000.png") > 0
    h, w = depth.shape
    inner = ndimage.binary_erosion(obj, iterations=6) & (depth > 0)
    assert inner.any(), "the box is not in frame 0 of the scripted capture"
    vv, uu = np.nonzero(inner)
    k = int(np.argmin((uu - w / 2) ** 2 + (vv - h / 2) ** 2))
    pos = (int(uu[k]), int(vv[k]))
    away = ~ndimage.binary_dilation(obj | grip, iterations=40) & (depth > 0)
    away[:20], away[-20:], away[:, :20], away[:, -20:] = False, False, False, False
    vv, uu = np.nonzero(away)
    negs = []
    for target in ((pos[0] + 180, pos[1] + 60), (pos[0] - 180, pos[1] + 60)):
        k = int(np.argmin((uu - target[0]) ** 2 + (vv - target[1]) ** 2))
        negs.append((int(uu[k]), int(vv[k])))
    return pos, negs


# ---------------------------------------------------------------------------- a. the run


@pytest.mark.slow
def test_run_shows_live_progress_then_pause_stop_and_emergency_stop(console: ConsoleServer, ui: Any) -> None:
    page = ui
    expect(_by(page, "stream-mode")).to_have_text("live")
    expect(_by(page, "cell-state")).to_have_text("idle")
    expect(_by(page, "objects-input")).to_have_value("box,can")
    expect(_by(page, "viewer-frame")).to_have_attribute("src", console.viewer_url)
    expect(_by(page, "btn-pause")).to_be_disabled()
    screenshot(page, "01_console_idle")

    page.evaluate(RECORD_PHASES)
    _by(page, "objects-input").fill("box")
    _by(page, "seed-input").fill("0")
    _by(page, "btn-start").click()
    expect(_by(page, "cell-state")).to_have_text("running")
    expect(_by(page, "btn-start")).to_be_disabled()
    # live progress pushed by the stream: a phase appears, then another one
    page.wait_for_function(
        "() => new Set(window.__phases.filter((p) => p && p !== '—')).size >= 2", timeout=90_000
    )
    phases = [p for p in page.evaluate("window.__phases") if p and p != "—"]
    assert len(set(phases)) >= 2, phases
    expect(_by(page, "stream-mode")).to_have_text("live")  # no fallback to polling
    assert float(_by(page, "cell-simtime").inner_text().split()[0]) > 0
    expect(_by(page, "cell-object")).not_to_have_text("—")
    expect(_by(page, "queue-item-0")).to_contain_text("current")
    run_scan = page.locator('#scan-rows [data-testid^="scan-status-"][data-state="capturing"]')
    expect(run_scan).to_have_count(1)
    run_scan_id = run_scan.get_attribute("data-testid").rsplit("-", 1)[1]
    screenshot(page, "02_run_live")

    # pause at once: a one-object run on a fast machine can end while the 3D view loads
    _by(page, "btn-pause").click()
    expect(_by(page, "cell-state")).to_have_text("paused")
    page.wait_for_timeout(1500)
    frozen = _by(page, "cell-simtime").inner_text()

    # the embedded 3D view, on its own (the paused cell's last cloud and grasps stay in it)
    view = page.context.new_page()
    view.goto(console.viewer_url)
    expect(view.locator("canvas").first).to_be_visible(timeout=30_000)
    view.wait_for_timeout(6000)
    screenshot(view, "03_viewer_3d", full_page=False)
    view.close()

    assert _by(page, "cell-simtime").inner_text() == frozen, "the cell went on while paused"
    expect(_by(page, "cell-state")).to_have_text("paused")
    _by(page, "btn-resume").click()
    expect(_by(page, "cell-state")).to_have_text("running")
    _by(page, "btn-stop").click()
    expect(_by(page, "cell-state")).to_have_text("stopping")
    expect(_by(page, "cell-message")).to_contain_text("after the current object")
    _by(page, "btn-estop").click()
    expect(_by(page, "cell-state")).to_have_text("estopped")
    expect(_by(page, "cell-message")).to_contain_text("emergency stop")
    # the run's thread halted: it failed the scan it was capturing
    expect(_by(page, f"scan-status-{run_scan_id}")).to_have_text("failed", timeout=60_000)
    expect(_by(page, "btn-reset")).to_be_enabled()
    screenshot(page, "04_emergency_stop")
    _by(page, "btn-reset").click()
    expect(_by(page, "cell-state")).to_have_text("idle", timeout=45_000)
    expect(_by(page, "btn-start")).to_be_enabled()

    # a refused command shows the API's detail in the status line
    page.evaluate("cellCommand('resume')")
    expect(_by(page, "status-line")).to_contain_text("cannot resume: the cell is idle")
    expect(_by(page, "status-line")).to_have_attribute("data-kind", "error")


# ---------------------------------------------------------------------------- b. review


def test_select_and_approve_a_scan(console: ConsoleServer, ui: Any) -> None:
    page = ui
    sid = console.scan_id
    expect(_by(page, f"scan-status-{sid}")).to_have_text("awaiting_review")
    _by(page, f"scan-select-{sid}").click()
    expect(_by(page, "review-title")).to_contain_text(f"#{sid} box")
    expect(_by(page, "review-status")).to_have_text("awaiting_review")
    strip = page.locator("#frame-strip img")
    n_frames = console.get(f"/api/scans/{sid}")["n_frames"]
    expect(strip).to_have_count(min(12, n_frames))
    assert strip.first.get_attribute("src") == f"/api/scans/{sid}/frames/0?kind=rgb"
    page.wait_for_function(
        "() => { const i = document.querySelector('#frame-strip img'); return i.complete && i.naturalWidth > 0; }"
    )
    assert strip.first.evaluate("(i) => [i.naturalWidth, i.naturalHeight]") == [640, 480]
    expect(_by(page, "coverage-text")).to_be_visible()
    expect(_by(page, "prompt-canvas")).to_have_attribute("data-ready", "1")
    expect(_by(page, "prompt-canvas")).to_have_attribute("data-frame", "0")
    screenshot(page, "05_scan_review")

    page.evaluate(RECORD_PROGRESS)  # watched by test d
    _by(page, "btn-approve").click()
    expect(_by(page, "review-status")).to_have_text("approved")
    expect(_by(page, f"scan-status-{sid}")).to_have_text("approved")
    expect(_by(page, "btn-approve")).to_be_disabled()
    expect(_by(page, "status-line")).to_contain_text("approved")
    job_ids = console.get(f"/api/scans/{sid}")["job_ids"]
    assert len(job_ids) == 1, job_ids
    jid = job_ids[0]
    expect(_by(page, f"job-row-{jid}")).to_be_visible()
    expect(_by(page, f"job-row-{jid}")).to_contain_text("reconstruct")
    console.state["job_id"] = jid
    screenshot(page, "06_scan_approved")


# ---------------------------------------------------------------------------- c. click prompts


def test_click_on_a_frame_shows_the_mask_overlay(console: ConsoleServer, ui: Any, tmp_path: Path) -> None:
    page = ui
    sid = console.scan_id
    canvas = _by(page, "prompt-canvas")
    expect(canvas).to_have_attribute("data-frame", "0")
    (u, v), negs = _prompt_pixels(console.capture_dir)
    W, H = canvas.evaluate("(c) => [c.width, c.height]")
    box = canvas.bounding_box()
    assert box is not None

    def css(p: tuple[int, int]) -> dict[str, float]:  # image pixel -> position on the canvas element
        return {"x": (p[0] + 0.5) * box["width"] / W, "y": (p[1] + 0.5) * box["height"] / H}

    canvas.click(position=css((u, v)))
    canvas.click(position=css(negs[0]), modifiers=["Shift"])
    canvas.click(position=css(negs[1]), button="right")
    points = canvas.evaluate("(c) => JSON.parse(c.dataset.points)")
    labels = canvas.evaluate("(c) => JSON.parse(c.dataset.labels)")
    assert labels == [1, 0, 0]
    for got, want in zip(points, [(u, v), *negs], strict=True):  # scaled from CSS to image pixels
        assert abs(got[0] - (want[0] + 0.5)) < 2 and abs(got[1] - (want[1] + 0.5)) < 2, (got, want)
    assert np.abs(_canvas_rgb(page, u, v) - GREEN).max() < 3
    assert np.abs(_canvas_rgb(page, *negs[0]) - RED).max() < 3
    assert np.abs(_canvas_rgb(page, *negs[1]) - RED).max() < 3

    with page.expect_response(
        lambda r: r.url.endswith(f"/api/scans/{sid}/segmentation") and r.request.method == "POST",
        timeout=120_000,
    ) as answer:
        _by(page, "btn-preview-mask").click()
    assert answer.value.status == 201, answer.value.text()
    seg = answer.value.json()
    assert seg["area_px"] > 0 and seg["status"] == "preview"
    expect(canvas).to_have_attribute("data-overlay", "shown", timeout=30_000)
    expect(_by(page, "prompt-info")).to_contain_text(f"mask: {seg['area_px']} px")
    expect(_by(page, "btn-accept-mask")).to_be_enabled()

    # the mask is the box, and the canvas shows it tinted over the frame
    mask = (
        np.asarray(Image.open(io.BytesIO(httpx.get(console.url + seg["mask_url"], timeout=30).content))) > 0
    )
    assert int(mask.sum()) == seg["area_px"]
    assert mask[v, u] and not mask[negs[0][1], negs[0][0]] and not mask[negs[1][1], negs[1][0]]
    truth = _png(console.capture_dir / "ground_truth" / "masks" / "000000.png") > 0
    iou = (mask & truth).sum() / (mask | truth).sum()
    assert iou > 0.5, f"the prompted mask overlaps the box by IoU {iou:.2f} only"
    rgb = _png(console.capture_dir / "rgb" / "000000.png")[..., :3].astype(float)
    yy, xx = np.mgrid[:H, :W]
    far = np.ones((H, W), bool)
    for p in [(u, v), *negs]:
        far &= (xx - p[0]) ** 2 + (yy - p[1]) ** 2 > 15**2
    inside = np.argwhere(ndimage.binary_erosion(mask, iterations=3) & far)[0]
    outside = np.argwhere(~ndimage.binary_dilation(mask, iterations=10) & far)[0]
    a = MASK_RGBA[3] / 255
    tinted = rgb[tuple(inside)] * (1 - a) + np.array(MASK_RGBA[:3]) * a
    assert np.abs(_canvas_rgb(page, int(inside[1]), int(inside[0])) - tinted).max() < 8
    assert np.abs(_canvas_rgb(page, int(outside[1]), int(outside[0])) - rgb[tuple(outside)]).max() < 3
    screenshot(page, "07_mask_overlay")


# ---------------------------------------------------------------------------- d. job -> asset -> MuJoCo


@pytest.mark.slow
def test_job_progress_reaches_done_and_the_urdf_zip_loads_in_mujoco(
    console: ConsoleServer, ui: Any, tmp_path: Path
) -> None:
    import mujoco

    page = ui
    jid = console.state.get("job_id")
    assert jid is not None, "test_select_and_approve_a_scan did not queue a job"
    status = _by(page, f"job-status-{jid}")
    page.wait_for_function(
        "(id) => ['succeeded', 'failed', 'cancelled'].includes("
        'document.querySelector(`[data-testid="job-status-${id}"]`)?.textContent)',
        arg=jid,
        timeout=330_000,
    )
    job = console.get(f"/api/jobs/{jid}")
    assert status.inner_text() == "succeeded", (
        f"job {jid}: {job['status']}: {job['error']}\n{job['log_tail']}"
    )
    bar = _by(page, f"job-progress-{jid}")
    assert float(bar.evaluate("(b) => b.value")) == 1.0
    expect(_by(page, f"job-pct-{jid}")).to_have_text("100%")
    seen = [float(val) for tid, val in page.evaluate("window.__progress") if tid == f"job-progress-{jid}"]
    assert any(0 < p < 1 for p in seen), f"the bar never showed progress between 0 and 1: {seen}"
    assert seen == sorted(seen), f"the bar went backwards: {seen}"
    expect(_by(page, f"job-cancel-{jid}")).to_be_disabled()
    screenshot(page, "08_job_done")

    aid = job["asset_id"]
    assert aid is not None
    console.state["asset_id"] = aid
    card = _by(page, f"asset-{aid}")
    expect(card).to_be_visible(timeout=30_000)
    expect(_by(page, f"asset-status-{aid}")).to_have_text("draft")
    metrics = _by(page, f"asset-metrics-{aid}").inner_text()
    assert "pieces" in metrics and " kg" in metrics and "mujoco ✓" in metrics, metrics
    glb = _by(page, f"asset-glb-{aid}").get_attribute("href")
    assert glb and glb.startswith(f"/api/assets/{aid}/files/visual/") and glb.endswith(".glb")
    r = httpx.get(console.url + glb, timeout=30)
    assert r.status_code == 200 and r.content[:4] == b"glTF"

    with page.expect_download(timeout=60_000) as dl:
        _by(page, f"asset-download-{aid}").click()
    zpath = tmp_path / dl.value.suggested_filename
    dl.value.save_as(zpath)
    assert zpath.suffix == ".zip"
    out = tmp_path / "asset"
    with zipfile.ZipFile(zpath) as z:
        z.extractall(out)
    urdfs = sorted(out.rglob("*.urdf"))
    assert len(urdfs) == 1, sorted(p.relative_to(out).as_posix() for p in out.rglob("*"))
    urdf = urdfs[0]
    assert (urdf.parent / "visual").is_dir() and (urdf.parent / "collision").is_dir()
    model = mujoco.MjModel.from_xml_path(str(urdf))  # meshes resolve relative to the URDF
    assert model.nbody >= 2 and model.ngeom >= 1 and model.nmesh >= 2, (model.nbody, model.ngeom, model.nmesh)
    data = mujoco.MjData(model)
    mujoco.mj_step(model, data, 10)
    assert np.isfinite(data.qpos).all()

    with page.expect_download(timeout=30_000) as dl_urdf:
        _by(page, f"asset-urdf-{aid}").click()
    alone = tmp_path / "alone.urdf"
    dl_urdf.value.save_as(alone)
    assert alone.read_bytes() == urdf.read_bytes()

    _by(page, f"asset-approve-{aid}").click()
    expect(_by(page, f"asset-status-{aid}")).to_have_text("approved")
    expect(_by(page, f"asset-approve-{aid}")).to_be_disabled()
    card.scroll_into_view_if_needed()
    screenshot(page, "09_asset_approved")


# ---------------------------------------------------------------------------- e. no stream


def test_the_page_polls_when_the_stream_fails(console: ConsoleServer, browser: Any) -> None:
    aid = console.state.get("asset_id")
    assert aid is not None, "the job test made no asset"
    context = browser.new_context(viewport={"width": 1280, "height": 900})
    try:
        page = context.new_page()
        page.route("**/api/stream", lambda route: route.abort())
        page.goto(console.url + "/")
        expect(_by(page, "stream-mode")).to_have_text("polling every 2 s")
        expect(_by(page, "cell-state")).to_have_text("idle")
        expect(_by(page, f"scan-status-{console.scan_id}")).to_have_text("approved")
        expect(_by(page, f"asset-status-{aid}")).to_have_text("approved")
        r = httpx.post(f"{console.url}/api/assets/{aid}/reject", timeout=30)  # another operator
        assert r.status_code == 200, r.text
        expect(_by(page, f"asset-status-{aid}")).to_have_text("rejected", timeout=20_000)
        screenshot(page, "10_polling_fallback")
    finally:
        context.close()
