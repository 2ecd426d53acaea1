"""End to end in a real browser: Debian's headless Chromium (driven by Selenium with
/usr/bin/chromium and /usr/bin/chromedriver; no browser download) uploads a scan to
`scanrig serve`, waits for the rig, checks the viewer draws the skeleton and lists 21
joints, drags a joint, plays a motion (three.js poses the joints as the glTF spec's
evaluation does), and downloads a GLB that the glTF Validator accepts."""
import os
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from scanrig.animate import accessor_array, load_rig_glb, posed_joints
from scanrig.skeleton import JOINT_NAMES

pytestmark = pytest.mark.slow  # a browser and a server


EXAMPLE = Path(__file__).parents[1] / "examples" / "scan.ply"
CHROMIUM, DRIVER = "/usr/bin/chromium", "/usr/bin/chromedriver"


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start_server(port, jobs):
    process = subprocess.Popen([sys.executable, "-m", "scanrig", "serve", "--port", str(port), "--jobs", str(jobs)],
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    start = time.monotonic()
    while True:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=1).close()
            return process
        except OSError:
            assert process.poll() is None, process.stdout.read()
            assert time.monotonic() - start < 60, "the server did not start"
            time.sleep(0.2)


@pytest.fixture(scope="module")
def server_url(tmp_path_factory, viewer_assets):
    port = _free_port()
    process = _start_server(port, tmp_path_factory.mktemp("jobs"))
    yield f"http://127.0.0.1:{port}"
    process.terminate()
    process.wait(timeout=30)


@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    if not (Path(CHROMIUM).exists() and Path(DRIVER).exists()):
        message = "the browser test needs Debian's chromium and chromium-driver (apt install chromium chromium-driver)"
        if os.environ.get("CI"):
            pytest.fail(message)
        pytest.skip(message)
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    downloads = tmp_path_factory.mktemp("downloads")
    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for argument in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--window-size=1280,800",
                     "--use-angle=swiftshader", "--enable-unsafe-swiftshader"):  # WebGL without a GPU
        options.add_argument(argument)
    options.add_experimental_option("prefs", {"download.default_directory": str(downloads),
                                              "download.prompt_for_download": False})
    driver = webdriver.Chrome(service=Service(DRIVER), options=options)
    driver.downloads = downloads
    yield driver
    driver.quit()


def _state(driver):
    return driver.find_element("tag name", "body").get_attribute("data-state")


def _wait(condition, timeout=180):
    start = time.monotonic()
    while not condition():
        assert time.monotonic() - start < timeout, "timed out"
        time.sleep(0.2)


def test_upload_view_correct_animate_download(server_url, browser, validator, tmp_path):
    from PIL import Image
    from selenium.webdriver.common.action_chains import ActionChains

    from selenium.webdriver.support.ui import Select

    browser.get(server_url)
    skeleton = Select(browser.find_element("id", "skeleton"))
    _wait(lambda: len(skeleton.options) >= 3, timeout=30)
    assert [o.text for o in skeleton.options][:1] == ["scanrig"]
    skeleton.select_by_value("biped")
    picker = browser.find_element("id", "file")  # it offers what the loader reads
    _wait(lambda: ".fbx" in (picker.get_attribute("accept") or "").split(","), timeout=30)
    assert "E57" in browser.find_element("id", "formats").text
    picker.send_keys(str(EXAMPLE))
    _wait(lambda: _state(browser) in ("done", "failed"))
    message = browser.find_element("id", "message").text
    assert _state(browser) == "done", message
    rig = browser.execute_script(
        "const r = await fetch(document.querySelector('#dl-json').href); return await r.json();")
    assert rig["skeleton"] == "biped"
    joints = browser.find_elements("css selector", "#joints li")
    assert len(joints) == 21 and joints[0].get_attribute("data-joint") == "hips"
    time.sleep(0.5)  # a few frames

    canvas = browser.find_element("id", "canvas")
    shot = tmp_path / "view.png"
    canvas.screenshot(str(shot))
    pixels = np.asarray(Image.open(shot).convert("RGB")).reshape(-1, 3).astype(int)
    background = np.median(pixels, axis=0)
    drawn = np.abs(pixels - background).sum(1) > 30
    assert drawn.mean() > 0.03, "the view is blank"
    red = (pixels[:, 0] > 150) & (pixels[:, 1] < 90) & (pixels[:, 2] < 120)
    assert red.sum() > 200, "no joint markers drawn"

    # drag the left elbow 40 px up: the server recomputes the skin, the page reloads it
    x, y = browser.execute_script("return window.scanrigViewer.jointOnPage('l_elbow')")
    rect = canvas.rect
    ActionChains(browser).move_to_element_with_offset(canvas, int(x - rect["x"] - rect["width"] / 2),
                                                      int(y - rect["y"] - rect["height"] / 2)) \
        .click_and_hold().move_by_offset(0, -20).move_by_offset(0, -20).release().perform()
    _wait(lambda: browser.find_element("tag name", "body").get_attribute("data-version") == "2", timeout=60)
    moved = browser.find_element("css selector", "#joints li[data-joint='l_elbow']")
    assert moved.get_attribute("class") == "moved"

    browser.find_element("id", "play").click()
    _wait(lambda: browser.find_element("id", "message").text.startswith("Playing"), timeout=60)
    # three.js poses the joints where the glTF spec's own evaluation puts them
    url = browser.execute_script("return window.scanrigViewer.animationUrl")
    animated = tmp_path / "walk.glb"
    animated.write_bytes(urllib.request.urlopen(server_url + url).read())
    rig = load_rig_glb(animated)
    times = accessor_array(rig.document, rig.document.animations[0].samplers[0].input)
    for key in (0, len(times) // 3, len(times) - 2):  # (at its end the looping clip is back at its start)
        seen = browser.execute_script(f"return window.scanrigViewer.jointsAt({float(times[key])})")
        ours = posed_joints(rig, key)[:, :3, 3]
        assert np.abs(np.array([seen[name] for name in JOINT_NAMES]) - ours).max() < 1e-3

    browser.find_element("id", "dl-glb").click()
    _wait(lambda: [p for p in browser.downloads.iterdir() if p.suffix == ".glb"], timeout=30)
    glb = next(p for p in browser.downloads.iterdir() if p.suffix == ".glb")
    assert glb.name == "scan.rig.glb"
    issues = validator(glb)
    assert issues["numErrors"] == 0, issues["messages"][:3]


def test_a_bad_upload_is_explained_in_the_page(server_url, browser, tmp_path):
    bad = tmp_path / "notes.ply"
    bad.write_text("these are not the droids you are looking for")
    browser.get(server_url)
    browser.find_element("id", "file").send_keys(str(bad))
    _wait(lambda: _state(browser) == "failed", timeout=30)
    message = browser.find_element("id", "message")
    assert "not a PLY" in message.text and message.get_attribute("class") == "error"


def test_the_page_survives_a_server_restart_and_keeps_a_permalink(browser, viewer_assets, tmp_path):
    """SIGKILL of the server mid-job: the page keeps retrying, and once the server is
    back (it resumes the job) shows the rig by itself; the job's permalink and the
    page's job list lead back to it."""
    import signal

    port, jobs = _free_port(), tmp_path / "jobs"
    server = _start_server(port, jobs)
    try:
        browser.get(f"http://127.0.0.1:{port}/")
        browser.find_element("id", "file").send_keys(str(EXAMPLE))
        _wait(lambda: "#job=" in browser.current_url, timeout=30)
        server.send_signal(signal.SIGKILL)
        server.wait()
        _wait(lambda: "retrying" in browser.find_element("id", "message").text, timeout=30)
        server = _start_server(port, jobs)
        _wait(lambda: _state(browser) in ("done", "failed"))
        assert _state(browser) == "done", browser.find_element("id", "message").text
        permalink = browser.current_url
        browser.get("about:blank")
        browser.get(permalink)
        _wait(lambda: _state(browser) == "done", timeout=60)
        assert len(browser.find_elements("css selector", "#joints li")) == 21
        assert len(browser.find_elements("css selector", "#history li a")) == 1
    finally:
        server.terminate()
        server.wait(timeout=30)
