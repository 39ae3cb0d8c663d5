"""The demo page (``GET /demo``) in a real headless Chromium (Debian's, driven by Selenium).

A person's path: the page lists the scenes, the intrinsics are prefilled for the bundled
sample, a file is chosen, "Localize" is pressed; the status and position shown must be the
REST answer's for the same request, with no console error. ``RELOC_DEMO_SCREENSHOT=PATH``
also saves the screenshot (the README's ``docs/demo_page.png`` is made that way).
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from selenium import webdriver
from selenium.webdriver.chrome.service import Service
from selenium.webdriver.common.by import By
from selenium.webdriver.support.select import Select
from selenium.webdriver.support.ui import WebDriverWait

from tests.fixtures.api import Live

pytestmark = pytest.mark.slow  # the full suite's; make check leaves it out

ROOT = Path(__file__).resolve().parents[2]
SAMPLE = ROOT / "examples" / "demo_frame.jpg"
REQUEST = json.loads((ROOT / "examples" / "localize_demo.json").read_text())
CHROMIUM, DRIVER = shutil.which("chromium"), shutil.which("chromedriver")

if not (CHROMIUM and DRIVER) and not os.environ.get("CI"):  # CI must have them (Makefile)
    pytest.skip("Debian's chromium and chromium-driver are not installed",
                allow_module_level=True)


@pytest.fixture(scope="module")
def browser() -> Iterator[webdriver.Chrome]:
    assert CHROMIUM and DRIVER, "install Debian's chromium and chromium-driver"
    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--window-size=1400,900",
                "--disable-dev-shm-usage"):
        options.add_argument(arg)
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(service=Service(executable_path=DRIVER), options=options)
    driver.set_page_load_timeout(30)
    yield driver
    driver.quit()


def by_id(driver: webdriver.Chrome, testid: str) -> webdriver.remote.webelement.WebElement:
    return driver.find_element(By.CSS_SELECTOR, f'[data-testid="{testid}"]')


def test_the_page_localizes_the_sample_like_the_rest_api(live: Live,
                                                         browser: webdriver.Chrome) -> None:
    browser.get(f"{live.rest}/demo")
    wait = WebDriverWait(browser, 30)
    wait.until(lambda d: len(Select(by_id(d, "scene-select")).options) >= 2)
    select = Select(by_id(browser, "scene-select"))
    assert {o.get_attribute("value") for o in select.options} == {"demo", "tabletop"}
    select.select_by_value("demo")
    for key in ("fx", "fy", "cx", "cy"):  # prefilled for the bundled sample
        assert float(by_id(browser, key).get_attribute("value") or "nan") == REQUEST["camera"][key]
    by_id(browser, "image-input").send_keys(str(SAMPLE))
    by_id(browser, "localize-button").click()
    wait.until(lambda d: by_id(d, "status").text in ("localized", "not_localized", "error"))

    rest = httpx.post(f"{live.rest}/v1/localize",
                      files={"image": ("frame.jpg", SAMPLE.read_bytes(), "image/jpeg")},
                      data={"request": json.dumps({"scene": "demo",
                                                   "camera": REQUEST["camera"]})},
                      timeout=60).json()
    assert by_id(browser, "status").text == rest["status"] == "localized"
    shown = [float(v) for v in by_id(browser, "position").text.split(",")]
    assert shown == [round(v, 3) for v in rest["pose"]["position"]]
    assert browser.find_element(By.ID, "solver").text == rest["quality"]["solver"]

    # The frame was drawn (not the blank canvas) and so was the map.
    drawn = browser.execute_script(
        "const c = document.getElementById('frame');"
        "const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;"
        "let n = 0; for (let i = 0; i < d.length; i += 4) n += d[i + 1] > 200 && d[i] < 90;"
        "return [c.width, c.height, n];")
    assert drawn[:2] == [REQUEST["camera"]["width"], REQUEST["camera"]["height"]]
    assert drawn[2] > 500, "no green (inlier) ellipse pixels on the frame"
    errors = [e for e in browser.get_log("browser") if e["level"] == "SEVERE"]
    assert not errors, errors
    shot = os.environ.get("RELOC_DEMO_SCREENSHOT")
    if shot:
        browser.save_screenshot(shot)


def test_the_page_sends_the_bundled_sample_without_a_file(live: Live,
                                                          browser: webdriver.Chrome) -> None:
    browser.get(f"{live.rest}/demo")
    wait = WebDriverWait(browser, 30)
    wait.until(lambda d: len(Select(by_id(d, "scene-select")).options) >= 2)
    assert Select(by_id(browser, "scene-select")).first_selected_option.get_attribute(
        "value") == "demo"  # the first scene with a detector is preselected
    by_id(browser, "localize-button").click()
    wait.until(lambda d: by_id(d, "status").text in ("localized", "not_localized", "error"))
    assert by_id(browser, "status").text == "localized"
    assert not [e for e in browser.get_log("browser") if e["level"] == "SEVERE"]


def test_the_page_loads_nothing_from_elsewhere(live: Live) -> None:
    r = httpx.get(f"{live.rest}/demo", timeout=10)
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    policy = r.headers["content-security-policy"]
    assert "default-src 'none'" in policy and "connect-src 'self'" in policy
    assert "http://" not in r.text and "https://" not in r.text
    assert httpx.get(f"{live.rest}/demo/sample.jpg", timeout=10).content == SAMPLE.read_bytes()


def test_the_page_works_with_api_keys(browser: webdriver.Chrome, tmp_path: Path) -> None:
    from service.api.access import new_key
    from service.api.settings import Settings
    from tests.fixtures.api import running

    key, line = new_key("demo-user", ["demo"])
    (tmp_path / "keys.txt").write_text(line + "\n")
    settings = Settings(scenes_dir=ROOT / "scene_maps", onnx_threads=1,
                        api_keys_file=tmp_path / "keys.txt")
    with running(settings) as live:
        browser.get(f"{live.rest}/demo")
        wait = WebDriverWait(browser, 30)
        wait.until(lambda d: by_id(d, "status").text == "error")  # no key: the list is refused
        assert "unauthorized" in browser.find_element(By.ID, "reason").text
        field = by_id(browser, "api-key")
        field.send_keys(key)
        field.send_keys("\t")  # change event: the scenes load with the key
        wait.until(lambda d: len(Select(by_id(d, "scene-select")).options) == 1)
        assert Select(by_id(browser, "scene-select")).options[0].get_attribute("value") == "demo"
        by_id(browser, "localize-button").click()
        wait.until(lambda d: by_id(d, "status").text in ("localized", "not_localized", "error"))
        assert by_id(browser, "status").text == "localized"
        errors = [e for e in browser.get_log("browser") if e["level"] == "SEVERE"
                  and "401" not in e["message"]]  # the refused list before the key, by design
        assert not errors, errors


def test_the_page_aligns_the_example_session_like_the_rest_api(
        live: Live, browser: webdriver.Chrome) -> None:
    browser.get(f"{live.rest}/demo")
    wait = WebDriverWait(browser, 30)
    wait.until(lambda d: len(Select(by_id(d, "scene-select")).options) >= 2)
    by_id(browser, "session-button").click()
    wait.until(lambda d: by_id(d, "status").text in ("localized", "not_localized", "error"))
    body = json.loads((ROOT / "examples" / "localize_session_demo.json").read_text())
    rest = httpx.post(f"{live.rest}/v1/localize/session", json=body, timeout=60).json()
    assert by_id(browser, "status").text == rest["status"] == "localized"
    shown = [float(v) for v in by_id(browser, "position").text.split(",")]
    assert shown == [round(v, 3) for v in rest["pose"]["position"]]
    assert browser.find_element(By.ID, "solver").text == "session_up"
    errors = [e for e in browser.get_log("browser") if e["level"] == "SEVERE"]
    assert errors == []
