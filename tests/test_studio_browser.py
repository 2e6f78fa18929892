"""`jaxik studio` end to end in a real browser: headless Chromium driven by Playwright.

The studio runs in a subprocess on a free port with `--state`, so the test reads the
server's document (the JSON it rewrites after every change) while it clicks and types in
the page, and compares screenshots of the 3D canvas before and after each action.
Skips with a one-line reason where Chromium or Playwright is missing (`.ci/run` installs
Chromium first).
"""

from __future__ import annotations

import io
import json
import os
import re
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("viser", reason="the studio extra (viser) is not installed")
playwright = pytest.importorskip("playwright.sync_api", reason="playwright is not installed")

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
if CHROMIUM is None:
    pytest.skip("no Chromium installed (apt-get install chromium)", allow_module_level=True)

pytestmark = pytest.mark.slow
UPLOAD_MB = 1  # the studio's upload limit here: a test file goes over it
DOCS = Path(__file__).resolve().parents[1] / "docs"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Studio:
    def __init__(self, tmp: Path):
        self.port = _free_port()
        self.state_path = tmp / "state.json"
        self.out = tmp / "exports"
        exe = Path(sys.executable).with_name("jaxik")
        env = dict(os.environ)
        self.log = open(tmp / "studio.log", "w")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen(
            [str(exe), "studio", "--port", str(self.port), "--out", str(self.out)]
            + ["--state", str(self.state_path), "--max-upload-mb", str(UPLOAD_MB)],
            stdout=self.log,
            stderr=subprocess.STDOUT,
            env=env,
        )
        self.url = f"http://127.0.0.1:{self.port}"

    def state(self) -> dict:
        return json.loads(self.state_path.read_text())

    def wait(self, cond, what: str, timeout: float = 60.0) -> dict:
        t0 = time.monotonic()
        last = None
        while time.monotonic() - t0 < timeout:
            if self.proc.poll() is not None:
                raise AssertionError(f"the studio exited: {self.log_text()}")
            try:
                last = self.state()
                if cond(last):
                    return last
            except (OSError, ValueError):
                pass
            time.sleep(0.2)
        raise AssertionError(f"timed out waiting for {what}; state: {last}")

    def log_text(self) -> str:
        self.log.flush()
        return Path(self.log.name).read_text()[-3000:]

    def stop(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
        self.log.close()


@pytest.fixture(scope="module")
def studio(tmp_path_factory):
    s = Studio(tmp_path_factory.mktemp("studio"))
    t0 = time.monotonic()
    while True:  # the server is up once it answers
        try:
            socket.create_connection(("127.0.0.1", s.port), timeout=1).close()
            break
        except OSError:
            if s.proc.poll() is not None or time.monotonic() - t0 > 60:
                s.stop()
                raise AssertionError(f"the studio did not start: {s.log_text()}") from None
            time.sleep(0.2)
    yield s
    s.stop()


@pytest.fixture(scope="module")
def page(studio):
    with playwright.sync_playwright() as p:
        browser = p.chromium.launch(
            executable_path=CHROMIUM,
            args=["--enable-unsafe-swiftshader", "--use-angle=swiftshader", "--no-sandbox"],
        )
        # SwiftShader draws every frame on the CPU, about half a core at 1280x860: the
        # tests draw at half resolution (the same layout), the README's picture at full
        scale = 1.0 if os.environ.get("JAXIK_UPDATE_SCREENSHOT") else 0.5
        page = browser.new_page(viewport={"width": 1280, "height": 860}, device_scale_factor=scale)
        page.goto(studio.url)
        yield page
        browser.close()


def _canvas(page) -> np.ndarray:
    from PIL import Image

    png = page.locator("canvas").first.screenshot()
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), np.float64)


def _row_inputs(page, label: str):
    """The text inputs of the GUI row labelled `label` (viser puts them beside the label)."""
    row = page.get_by_text(label, exact=True).first.locator("xpath=../../..")
    return row.locator("input:not([type=hidden]):not([type=checkbox])")


def _type(page, label: str, values) -> None:
    boxes = _row_inputs(page, label)
    for k, v in enumerate(values):
        box = boxes.nth(k)
        box.fill(str(v))
        box.press("Enter")


def _changed(before: np.ndarray, page, what: str, timeout: float = 20.0) -> np.ndarray:
    """Wait until the canvas differs from `before` (mean absolute difference per pixel)."""
    t0 = time.monotonic()
    while True:
        after = _canvas(page)
        diff = np.abs(after - before).mean() if after.shape == before.shape else np.inf
        if diff > 0.05:
            return after
        if time.monotonic() - t0 > timeout:
            raise AssertionError(f"{what}: the picture did not change (mean diff {diff:.4f})")
        time.sleep(0.3)


def test_page_loads_and_the_canvas_shows_the_character(studio, page):
    page.wait_for_selector("text=jaxik studio", timeout=30000)
    page.wait_for_selector("text=ready", timeout=180000)
    state = studio.wait(lambda s: s["frames"] > 1, "the document")
    assert state["source"] == "built-in walker"
    time.sleep(1.0)
    img = _canvas(page)
    # a blank canvas is one colour; the grid and the character give many, and contrast
    assert img.std() > 8, img.std()
    assert len(np.unique(img.reshape(-1, 3).astype(np.uint8), axis=0)) > 200
    dark = (img.mean(axis=-1) < 200).mean()  # the body and grid lines against a light sky
    assert 0.002 < dark < 0.9, dark


def test_select_lock_frame_target_apply(studio, page):
    page.wait_for_selector("text=ready", timeout=180000)
    # select a bone in the bone tree
    page.get_by_label("Bone", exact=True).first.click()
    page.get_by_role("option", name="RightHand", exact=False).first.click()
    studio.wait(lambda s: s["selection"] == "RightHand", "the selection")
    shot = _canvas(page)

    # lock it: the document records it and the bone turns red
    page.get_by_role("button", name="Lock RightHand", exact=True).click()
    studio.wait(lambda s: s["locks"] == ["RightHand"], "the lock")
    shot = _changed(shot, page, "lock")

    # a second tab shows the same document, and its action reaches the first tab
    other = page.context.browser.new_page()
    other.goto(studio.url)
    other.get_by_role("button", name="Unlock RightHand", exact=True).click(timeout=180000)
    studio.wait(lambda s: s["locks"] == [], "the unlock from the second tab")
    page.get_by_role("button", name="Lock RightHand", exact=True).wait_for(timeout=30000)
    other.close()

    # move the frame slider (its number box)
    _type(page, "Frame", [40])
    studio.wait(lambda s: s["frame"] == 40, "the frame")
    shot = _changed(shot, page, "frame")

    # set a target numerically: the hand's position moved up and forward
    x, y, z = (float(b.input_value()) for b in _row_inputs(page, "Target").all()[:3])
    goal = (round(x + 0.05, 3), round(y + 0.25, 3), round(z + 0.1, 3))
    _type(page, "Target", goal)
    state = studio.wait(
        lambda s: (
            s["targets"]
            and np.allclose(s["targets"][0]["position"], goal, atol=1e-3)
            and s["targets"][0]["bone"] == "RightHand"
        ),
        "the target",
    )
    assert state["targets"][0]["frame"] == 40
    shot = _changed(shot, page, "target")
    preview = studio.wait(
        lambda s: s["shown"]["solved"] and s["shown"]["frame"] == 40, "the preview"
    )["shown"]["positions"]

    # apply to the clip: a layer is made from the target, and the curves appear
    page.get_by_role("button", name="Apply to the clip").click()
    state = studio.wait(lambda s: s["layers"] and "IK edit" in s["message"], "the apply", 240)
    assert state["targets"] == [] and state["layers"][0]["kind"] == "edit"
    assert "every constraint holds" in state["message"], state["message"]
    # the frame is what the drag showed, every bone within 1e-3 of the height
    shown = studio.wait(lambda s: not s["shown"]["solved"], "the applied frame")
    gap = np.linalg.norm(np.subtract(shown["shown"]["positions"], preview), axis=-1)
    assert gap.max() <= 1e-3 * shown["height"], gap.max()
    assert "applying" not in shown["message"]  # the status line is not stale
    page.get_by_text("Edit curves", exact=True).click()
    page.wait_for_selector("img", timeout=30000)
    page.get_by_text("Ghost of the original", exact=True).click()
    for folder in ("Timeline", "Bone"):  # folded, so the picture shows the IK panel and curves
        page.get_by_text(folder, exact=True).first.click()
    for button in page.locator("[class*=Notification] button").all():
        button.click()  # the "software WebGL" note of a headless browser
    time.sleep(1.5)
    # the README's picture: refreshed with JAXIK_UPDATE_SCREENSHOT=1
    shot_path = studio.out.parent / "studio.png"
    page.screenshot(path=str(shot_path))
    if os.environ.get("JAXIK_UPDATE_SCREENSHOT"):
        shutil.copy(shot_path, DOCS / "studio.png")

    # undo brings the target back and removes the layer
    page.get_by_role("button", name=re.compile("^Undo apply")).click()
    state = studio.wait(lambda s: not s["layers"], "the undo")
    assert len(state["targets"]) == 1

    # the target's marker on the timeline: chosen, deleted (one step), undone
    for folder in ("Timeline",):
        page.get_by_text(folder, exact=True).first.click()
    page.get_by_label("Marker", exact=True).first.click()
    page.get_by_role("option", name="target RightHand@40").first.click()
    page.get_by_role("button", name="Delete the marker").click()
    studio.wait(lambda s: s["targets"] == [], "the marker deleted")
    page.get_by_role("button", name=re.compile("^Undo delete target")).click()
    studio.wait(lambda s: len(s["targets"]) == 1, "the marker back")

    # a refused frame number goes back to the document's in its box
    page.get_by_label("Marker", exact=True).first.click()
    page.get_by_role("option", name="target RightHand@40").first.click()
    _type(page, "Move the marker to frame", [999])
    page.get_by_role("button", name="Move the marker").click()
    studio.wait(lambda s: "outside the clip" in s["error"], "the refusal")
    box = _row_inputs(page, "Move the marker to frame").first
    t0 = time.monotonic()
    while box.input_value() != "40" and time.monotonic() - t0 < 10:
        time.sleep(0.2)
    assert box.input_value() == "40"


def test_errors_show_in_the_page_by_name_and_change_nothing(studio, page, tmp_path):
    """An unreachable target and a broken upload: the page names the problem (the target's
    bone and distance, the file and line), and the document is as it was."""
    page.wait_for_selector("text=ready", timeout=180000)
    if studio.state()["selection"] != "RightHand":  # run on its own, it selects the hand
        page.get_by_label("Bone", exact=True).first.click()
        page.get_by_role("option", name="RightHand", exact=False).first.click()
        studio.wait(lambda s: s["selection"] == "RightHand", "the selection")
    x, y, z = (float(b.input_value()) for b in _row_inputs(page, "Target").all()[:3])
    far = [round(x, 3), round(y + 100.0, 3), round(z, 3)]  # 100 m up: out of any reach
    _type(page, "Target", far)
    # the boxes show rounded numbers: x and z may keep the unrounded value they had
    state = studio.wait(
        lambda s: any(np.allclose(t["position"], far, atol=0.01) for t in s["targets"]),
        "the far target",
    )
    # shown, not forced: the gap drawn with its distance, the body where it stands
    shown = studio.wait(lambda s: s["shown"]["gaps"], "the gap")["shown"]
    assert shown["gaps"][0][0] == "RightHand" and 90 < shown["gaps"][0][1] < 100.5
    page.get_by_role("button", name="Apply to the clip").click()
    after = studio.wait(lambda s: "out of reach by" in s["message"], "the apply", 240)
    assert len(after["layers"]) == len(state["layers"]) + 1
    page.get_by_role("button", name=re.compile("^Undo apply")).click()
    studio.wait(lambda s: s["layers"] == state["layers"], "the undo")

    # an upload over the limit is refused from its declared size
    big = tmp_path / "big.bvh"
    big.write_bytes(b"HIERARCHY\n" + b" " * (UPLOAD_MB * 2**20 + 1000))
    row = page.get_by_text("Open a character (.bvh .glb .gltf .ikf)", exact=True)
    with page.expect_file_chooser() as chooser:
        row.click()
    chooser.value.set_files(str(big))
    studio.wait(lambda s: "uploads are limited to 1 MB" in s["error"], "the size refusal")

    bad = tmp_path / "broken.bvh"
    bad.write_text("HIERARCHY\nROOT Hips\n{\n  OFFSET 0 0 zero\n")
    row = page.get_by_text("Open a character (.bvh .glb .gltf .ikf)", exact=True)
    with page.expect_file_chooser() as chooser:
        row.click()
    chooser.value.set_files(str(bad))
    page.get_by_text(re.compile(r"broken\.bvh:4: expected 3 numbers after OFFSET")).first.wait_for(
        timeout=30000
    )
    last = studio.wait(lambda s: "broken.bvh" in s["error"], "the upload error")
    assert last["source"] == state["source"] and last["frames"] == state["frames"]
    assert last["targets"] == state["targets"]
