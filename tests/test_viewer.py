"""The viewer page (``GET /viewer``) in a real browser against a live ``tadp serve``: Debian's headless Chromium
driven by Selenium through chromedriver. A real frame is uploaded through the page's file input; the box count
it shows must equal ``/detect``'s JSON, and its screenshot must have the box colour where each box lies."""

from __future__ import annotations

import io
import os
import shutil

import httpx
import numpy as np
import pytest

from support import running_server

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMEDRIVER = shutil.which("chromedriver")


@pytest.fixture(scope="module")
def browser():
    missing = [name for name, path in (("chromium", CHROMIUM), ("chromedriver", CHROMEDRIVER)) if path is None]
    if missing:
        reason = f"the viewer test needs {' and '.join(missing)} (apt-get install chromium chromium-driver)"
        if os.environ.get("CI"):
            pytest.fail(reason + "; CI must run it")
        pytest.skip(reason)
    pytest.importorskip("selenium", reason="the viewer test needs selenium (make setup installs it)")
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for argument in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                     "--window-size=1000,1000", "--force-device-scale-factor=1"):
        options.add_argument(argument)
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=options)
    yield driver
    driver.quit()


def test_viewer_page_is_self_contained(shipped_onnx):
    from support import app_client

    with app_client(shipped_onnx[0]) as client:
        page = client.get("/viewer")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    assert "http://" not in page.text and "https://" not in page.text  # nothing fetched from elsewhere
    assert "default-src 'self'" in page.headers["content-security-policy"]


def test_viewer_draws_the_boxes_detect_returns(browser, shipped_onnx, kitti_dir):
    from PIL import Image
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    frame = kitti_dir / "velodyne" / "000008.bin"
    with running_server(str(shipped_onnx[0])) as (base, _):
        expected = httpx.post(f"{base}/detect", content=frame.read_bytes(),
                              headers={"content-type": "application/octet-stream"}, timeout=60).json()
        assert len(expected["boxes"]) > 0
        browser.get(f"{base}/viewer")
        browser.find_element(By.ID, "file").send_keys(str(frame))
        WebDriverWait(browser, 60).until(lambda d: d.execute_script("return document.body.dataset.state") == "drawn")
        shown = int(browser.find_element(By.ID, "box-count").text)
        assert shown == int(browser.find_element(By.ID, "box-total").text) == len(expected["boxes"])
        page_boxes = browser.execute_script("return window.tadpViewer.result.boxes")
        assert [(b["x"], b["y"], b["score"]) for b in page_boxes] == [
            (b["x"], b["y"], b["score"]) for b in expected["boxes"]]
        # Where each box's front edge lies on the page, the screenshot has the box colour.
        origin = browser.execute_script("const r = document.getElementById('bev').getBoundingClientRect();"
                                        "return [r.left, r.top];")
        fronts = browser.execute_script(
            "return window.tadpViewer.result.boxes.map(b => window.tadpViewer.toCanvas("
            "b.x + b.l / 2 * Math.cos(b.yaw), b.y + b.l / 2 * Math.sin(b.yaw)));")
        shot = np.asarray(Image.open(io.BytesIO(browser.get_screenshot_as_png())).convert("RGB")).astype(int)
        car = np.array([40, 220, 90])
        for column, row in fronts:
            c, r = int(round(origin[0] + column)), int(round(origin[1] + row))
            patch = shot[r - 2: r + 3, c - 2: c + 3].reshape(-1, 3)
            assert (np.abs(patch - car).max(axis=1) <= 8).any(), (column, row)
        # Away from every box, no box colour: the check above is not met by the whole picture.
        assert (np.abs(shot.reshape(-1, 3) - car).max(axis=1) <= 8).mean() < 0.01
        # The score slider hides the boxes below it, and the count says so.
        scores = sorted(b["score"] for b in expected["boxes"])
        browser.execute_script(f"const s = document.getElementById('score'); s.value = {scores[-1]};"
                               "s.dispatchEvent(new Event('input'));")
        threshold = float(browser.execute_script("return document.getElementById('score').value"))
        kept = sum(score >= threshold for score in scores)
        assert int(browser.find_element(By.ID, "box-count").text) == kept
        assert kept < len(scores) or scores[0] >= threshold
