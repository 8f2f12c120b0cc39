"""The control-room page in headless Chromium: an alarm published while the page is open
appears without a reload, its train's wheel diagram, data faults and strain plot show, and it
can be acknowledged from the page.  Saves a screenshot to test-artifacts/.

Needs Debian's chromium and chromium-driver (``.ci/install-browser``) and the test extra
``selenium``; skipped with the reason when either is missing.
"""

import shutil
from pathlib import Path

import pytest

selenium = pytest.importorskip("selenium", reason="selenium is not installed (pip install selenium)")
from selenium import webdriver  # noqa: E402
from selenium.webdriver.chrome.service import Service  # noqa: E402
from selenium.webdriver.common.by import By  # noqa: E402
from selenium.webdriver.common.keys import Keys  # noqa: E402
from selenium.webdriver.support import expected_conditions as ec  # noqa: E402
from selenium.webdriver.support.ui import WebDriverWait  # noqa: E402

from schemas.messages import alarm_id  # noqa: E402
from services.api.app import create_app  # noqa: E402
from tests.services.test_api_fixtures import (live_server, make_passage, publish, recording_index,  # noqa: E402
                                              wheels, write_recording)

CHROMIUM = Path("/usr/bin/chromium")
CHROMEDRIVER = Path("/usr/bin/chromedriver")
ARTIFACTS = Path(__file__).resolve().parents[2] / "test-artifacts"
KEY = "correct-horse-battery-staple"

pytestmark = pytest.mark.skipif(not (CHROMIUM.exists() and CHROMEDRIVER.exists()),
                                reason="chromium / chromedriver missing: run .ci/install-browser")


@pytest.fixture
def browser(tmp_path, monkeypatch):
    monkeypatch.setenv("SE_OFFLINE", "true")  # Selenium Manager must not look anything up
    profile = tmp_path / "chromium-profile"
    options = webdriver.ChromeOptions()
    options.binary_location = str(CHROMIUM)
    for flag in ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync",
                 f"--user-data-dir={profile}", "--window-size=1400,1000"):
        options.add_argument(flag)
    driver = webdriver.Chrome(service=Service(executable_path=str(CHROMEDRIVER)), options=options)
    try:
        yield driver
    finally:
        driver.quit()
        shutil.rmtree(profile, ignore_errors=True)


def _recorded_train(data_dir, n, faulty, degraded=()):
    p = make_passage(t_start_s=1_797_149_702.12 + 600 * n).model_copy(update={"degraded": list(degraded)})
    verdicts = wheels(p, faulty)
    return p, verdicts, recording_index(p, write_recording(data_dir, p, verdicts), alarms=len(faulty))


def test_a_new_alarm_appears_live_and_can_be_acknowledged(tmp_path, browser):
    app = create_app(tmp_path / "trackside.sqlite", api_key=KEY)
    publish(app.state.ingestor, *_recorded_train(tmp_path, 0, {(2, "right"): ("watch", 0.05)}))
    wait = WebDriverWait(browser, 15)
    with live_server(app) as base:
        browser.get(base + "/")
        wait.until(ec.text_to_be_present_in_element((By.ID, "link"), "live"))
        assert len(browser.find_elements(By.CSS_SELECTOR, "#alarms tbody tr")) == 1

        p, verdicts, index = _recorded_train(tmp_path, 1, {(1, "left"): ("urgent", 0.3)},
                                             degraded=["grating NF05 dead, excluded"])
        publish(app.state.ingestor, p, verdicts, index)
        new_id = alarm_id(p.passage_id, 1, "left")
        row = wait.until(ec.presence_of_element_located((By.CSS_SELECTOR, f'tr[data-alarm-id="{new_id}"]')))
        assert row.find_element(By.CSS_SELECTOR, "td.tier").text == "urgent"
        assert browser.find_elements(By.CSS_SELECTOR, "#alarms tbody tr")[0] == row  # newest on top

        row.click()  # the train's wheel diagram and the wheel's detail
        wait.until(ec.presence_of_element_located((By.CSS_SELECTOR, '#wheels circle.tier-urgent[data-wheel="1/left"]')))
        wait.until(ec.presence_of_element_located((By.CSS_SELECTOR, "#strain-plots svg path")))
        assert "tier urgent" in browser.find_element(By.ID, "wheel-verdict").text
        assert "0.30 mm fresh" in browser.find_element(By.ID, "wheel-verdict").text
        # the operator sees that this train's verdicts rest on fewer gratings
        assert "data degraded: grating NF05 dead" in browser.find_element(By.ID, "train-summary").text

        key = browser.find_element(By.ID, "key")
        key.send_keys(KEY, Keys.TAB)
        row.find_element(By.CSS_SELECTOR, "button.ack").click()
        browser.find_element(By.ID, "ack-operator").send_keys("J. Doe")
        browser.find_element(By.ID, "ack-comment").send_keys("wheelset booked for the depot")
        browser.find_element(By.ID, "ack-submit").click()
        wait.until(lambda d: "ack: J. Doe" in d.find_element(By.CSS_SELECTOR, f'tr[data-alarm-id="{new_id}"]').text)
        ARTIFACTS.mkdir(exist_ok=True)
        browser.save_screenshot(str(ARTIFACTS / "control-room.png"))
    assert app.state.store.alarm(new_id)["acked_by"] == "J. Doe"
