"""`xstreamvggt ui`: the page's backend (staging uploads, rendering a run) and the page itself, driven
in a real headless Chromium with Selenium against a real server (tiny model, loopback)."""

from __future__ import annotations

import io
import os
import re
import shutil
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from xstreamvggt_client.sinks.glb import read_glb_points
from xstreamvggt_client.ui import Run, UIBackend, confidence_image, memory_text
from xstreamvggt_server.launcher import ServerProcess, free_port

from conftest import EXAMPLE_BUILDING, REPO, TINY

CLEAR_RGB = (26, 26, 31)  # the 3D view's clear colour (0.1, 0.1, 0.12) in 8 bits


def _backend(tmp_path) -> UIBackend:
    return UIBackend(lambda: None, "127.0.0.1:1", tmp_path / "work")


def test_uploads_become_one_folder_in_name_order_or_one_video(tmp_path):
    b = _backend(tmp_path)
    photos = sorted(EXAMPLE_BUILDING.iterdir())
    run_dir = tmp_path / "r1"
    run_dir.mkdir()
    shot = np.full((20, 30, 3), 200, np.uint8)
    folder = b.stage_inputs([str(p) for p in reversed(photos)], [shot], run_dir)
    staged = sorted(folder.iterdir())
    assert [p.name.split("_", 1)[1] for p in staged] == [p.name for p in photos] + ["webcam.png"]
    assert staged[0].read_bytes() == photos[0].read_bytes()  # the file's own bytes, sent as they are
    np.testing.assert_array_equal(np.asarray(Image.open(staged[-1])), shot)
    video = tmp_path / "clip.mp4"
    video.write_bytes(b"")
    run2 = tmp_path / "r2"
    run2.mkdir()
    assert b.stage_inputs([str(video)], [], run2) == video
    for files, shots, message in ([[str(video), str(photos[0])], [], "not both"],
                                  [[str(tmp_path / "notes.txt")], [], "not an image or video"],
                                  [[], [], "upload photos"]):
        run_n = tmp_path / f"r{len(list(tmp_path.iterdir()))}"
        run_n.mkdir()
        with pytest.raises(ValueError, match=message):
            b.stage_inputs(files, shots, run_n)


def _synthetic_run(tmp_path) -> Run:
    rng = np.random.default_rng(0)
    S, H, W = 2, 6, 8
    arrays = {"images": rng.uniform(0, 1, (S, 3, H, W)).astype(np.float32),
              "world_points": rng.normal(size=(S, H, W, 3)).astype(np.float32),
              "world_points_conf": rng.uniform(1, 5, (S, H, W)).astype(np.float32),
              "depth": rng.uniform(1, 3, (S, H, W, 1)).astype(np.float32),
              "depth_conf": rng.uniform(1, 5, (S, H, W)).astype(np.float32)}
    summary = {"frames": S, "server": "s:1", "model": "m", "input_size": [H, W], "fps": 3.5,
               "latency_ms": {"p50": 10.0, "p95": 20.0}, "peak_cache_bytes": 3 * 2**20, "cache_budget_bytes": 8 * 2**20,
               "granted_budget_bytes": 10 * 2**20, "workspace_bytes": 2 * 2**20, "frames_dropped": 0}
    out = tmp_path / "out"
    out.mkdir()
    return Run(out, arrays, summary)


def test_render_filters_the_cloud_by_the_slider_and_reports_memory(tmp_path):
    b = _backend(tmp_path)
    run = _synthetic_run(tmp_path)
    glb0, depth, conf, text = b.render(run, 0.0, frame=1)
    glb50, *_ = b.render(run, 50.0, frame=1)
    assert glb0 != glb50  # a new file per slider value (the browser reloads it)
    n_all, n_half = len(read_glb_points(glb0)[0]), len(read_glb_points(glb50)[0])
    assert n_all == 2 * 6 * 8  # 96 scattered points: none share a voxel of the auto size (diagonal / 512)
    assert n_half < n_all
    assert depth.shape == (6, 8, 3) and depth.dtype == np.uint8 and conf.shape == (6, 8, 3)
    assert "3.00 MiB" in text and "FPS: **3.50**" in text and f"{n_all} points" in text
    c = run.arrays["depth_conf"][1]
    low = c < 3.0
    assert (confidence_image(c, 3.0)[low] == 80).all() and not (confidence_image(c, 3.0)[~low] == 80).all()
    assert "10.00 MiB" in memory_text(run.summary)


def _wait_http(url: str, proc: subprocess.Popen, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"`xstreamvggt ui` exited with {proc.returncode}")
        try:
            with urllib.request.urlopen(url, timeout=2) as r:
                if r.status == 200:
                    return
        except OSError:
            time.sleep(0.5)
    raise AssertionError(f"{url} did not answer within {timeout_s} s")


@pytest.mark.slow
@pytest.mark.deploy("chromium", "chromedriver")
@pytest.mark.timeout(240)
def test_page_streams_the_photos_and_shows_the_cloud_and_depth(tmp_path):
    pytest.importorskip("gradio")
    pytest.importorskip("selenium")
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    port = free_port()
    work = tmp_path / "runs"
    with ServerProcess.start(["--model-config", str(TINY / "config.json"), "--weights", str(TINY / "weights.safetensors"),
                              "--metrics-port", "off", "--device", "cpu", "--capacity-bytes", str(4 << 30),
                              "--size", "154"], timeout_s=120.0, cwd=REPO) as server:
        env = dict(os.environ, GRADIO_ANALYTICS_ENABLED="False")
        ui = subprocess.Popen([sys.executable, "-m", "xstreamvggt", "ui", "--server", server.address, "--host", "127.0.0.1",
                               "--port", str(port), "--work-dir", str(work)], cwd=REPO, env=env,
                              stdout=subprocess.DEVNULL, stderr=open(tmp_path / "ui.log", "wb"))
        driver = None
        try:
            url = f"http://127.0.0.1:{port}/"
            _wait_http(url, ui, 90)
            opts = webdriver.ChromeOptions()
            opts.binary_location = shutil.which("chromium")  # Debian's; Selenium's own downloads are not used
            for a in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--window-size=1400,1050",
                      "--enable-unsafe-swiftshader", "--use-angle=swiftshader", "--ignore-gpu-blocklist"):
                opts.add_argument(a)
            driver = webdriver.Chrome(service=Service(shutil.which("chromedriver")), options=opts)
            driver.get(url)
            upload = WebDriverWait(driver, 60).until(
                lambda d: d.find_element(By.CSS_SELECTOR, "#xsv-files input[type=file]"))
            photos = sorted(str(p) for p in EXAMPLE_BUILDING.iterdir())
            upload.send_keys("\n".join(photos))
            files_box = driver.find_element(By.ID, "xsv-files")
            def listed(d) -> bool:  # every upload listed (textContent: the list scrolls; name parts are split)
                text = re.sub(r"\s", "", files_box.get_attribute("textContent"))
                return all(Path(p).name in text for p in photos)

            WebDriverWait(driver, 30).until(listed)
            driver.find_element(By.ID, "xsv-run").click()
            depth = WebDriverWait(driver, 120).until(lambda d: d.find_elements(By.CSS_SELECTOR, "#xsv-depth img"))[0]
            WebDriverWait(driver, 30).until(lambda d: d.execute_script(
                "return arguments[0].complete && arguments[0].naturalWidth", depth) == 154)
            assert driver.execute_script("return arguments[0].naturalHeight", depth) == 112  # 512x384 photos at 154
            stats = WebDriverWait(driver, 30).until(
                lambda d: (t := d.find_element(By.ID, "xsv-stats").text) and "frames" in t and t)
            assert "9 frames" in stats and "FPS" in stats and "MiB" in stats
            canvas = WebDriverWait(driver, 30).until(lambda d: d.find_elements(By.CSS_SELECTOR, "#xsv-cloud canvas"))[0]
            driver.execute_script("window.scrollTo(0, 0)")

            def points_drawn(d) -> int:  # pixels of the 3D view that are not its clear colour
                shot = Image.open(io.BytesIO(d.get_screenshot_as_png())).convert("RGB")
                r = d.execute_script("const b = arguments[0].getBoundingClientRect();"
                                     "return [b.left, b.top, b.right, b.bottom];", canvas)
                view = np.asarray(shot.crop(tuple(int(v) for v in r)), np.int16)
                return int((np.abs(view - CLEAR_RGB).sum(-1) > 30).sum())

            WebDriverWait(driver, 30, poll_frequency=1).until(lambda d: points_drawn(d) > 500)
            time.sleep(1)
            driver.save_screenshot(str(tmp_path / "ui.png"))
            if os.environ.get("XSV_UI_SCREENSHOT"):  # docs/images/ui.png is made this way
                driver.save_screenshot(os.environ["XSV_UI_SCREENSHOT"])
            # The cloud on the page is the run's GLB, with the point count the page reports.
            glbs = sorted(work.glob("run_*/out/scene_p*.glb"))
            assert len(glbs) == 1
            shown = int(re.search(r"cloud: (\d+) points", stats).group(1))
            assert len(read_glb_points(glbs[0])[0]) == shown > 0
        finally:
            if driver is not None:
                driver.quit()
            ui.terminate()
            try:
                ui.wait(10)
            except subprocess.TimeoutExpired:
                ui.kill()
                ui.wait()


@pytest.mark.slow
def test_ui_without_gradio_or_with_a_bad_port_is_one_line(monkeypatch, capsys):
    from xstreamvggt.cli import main

    assert main(["ui", "--server", "127.0.0.1:1", "--port", "0"]) == 2
    assert "--port must be in 1..65535" in capsys.readouterr().err
    monkeypatch.setitem(sys.modules, "gradio", None)  # import gradio -> ImportError
    assert main(["ui", "--server", "127.0.0.1:1"]) == 2
    err = capsys.readouterr().err
    assert "pip install 'xstreamvggt[ui]'" in err and len(err.strip().splitlines()) == 1
