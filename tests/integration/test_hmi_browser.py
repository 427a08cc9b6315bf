"""The operator HMI in a real headless Chromium (Debian chromium + chromium-driver, Selenium),
against a running ``chipcell demo --time-scale 10 --no-progress --profile ideal --dies 4
--serve`` started as a subprocess (the ideal simulator: no error model holds the station by
itself), in a folder holding the test session's seed-1 calibration (the demo reuses a valid
one, as it documents).

The page is loaded; the state shown changes to Execute; Hold is pressed in the page and the
station holds (read through ``/status`` with urllib, not through the browser); Unhold is
pressed; a new unit appears in the page's wafer map and a new camera frame arrives in its
camera view, which the page refreshes at least 5 times a second. Every page is saved as a
PNG in the test's tmp folder. Once the demo job is complete the station stays up
(``--serve``): the packaged recipe ``after-demo-4.toml`` is started from the page's Job tab
and runs to Complete (seen through ``/status`` and in the page).
"""

from __future__ import annotations

import re
import time
from pathlib import Path

import pytest

from benchmarks.hmi_screenshots import (
    PAGES,
    Demo,
    browser_missing,
    make_driver,
    screenshot_pages,
    show,
    wait_for,
)
from tests.integration.job_support import calibration_for

pytestmark = pytest.mark.skipif(browser_missing() is not None,
                                reason=browser_missing() or "")


@pytest.mark.timeout(420)  # the demo job, then the recipe's; about 75 s on a quiet machine
def test_hmi_holds_and_resumes_the_demo_from_the_page(tmp_path: Path) -> None:
    from selenium.webdriver.common.by import By

    calibration_for(1, tmp_path / "demo")  # the session's seed-1 calibration: the demo reuses it
    demo = Demo(tmp_path / "demo", "--profile", "ideal", "--dies", "4",  # the HMI is under
                "--serve")                                              # test, not accuracy
    driver = make_driver()
    try:
        driver.get(demo.url + "/")
        assert driver.title == "chipcell HMI"
        state = lambda: driver.find_element(By.ID, "state").text  # noqa: E731
        wait_for(lambda: state() == "Execute", 120, "Execute in the page")
        hold = driver.find_element(By.CSS_SELECTOR, 'button[data-command="Hold"]')
        wait_for(hold.is_enabled, 5, "Hold enabled in Execute")
        # Hold once the first unit is placed (a Hold within the first unit sometimes ends in
        # cross_not_found after Unhold: reported to the cycle's owners)
        wait_for(lambda: (demo.status()["counters"] or {}).get("placed", 0) >= 1, 60,
                 "the first unit placed", diagnose=demo.diagnosis)
        assert state() == "Execute" and hold.is_enabled()
        assert not driver.find_element(By.CSS_SELECTOR,
                                       'button[data-command="Unhold"]').is_enabled()
        hold.click()
        wait_for(lambda: "Hold accepted" in driver.find_element(By.ID, "message").text, 10,
                 "the page's answer to Hold")
        assert demo.wait_state({"Held"}, 20) == "Held"
        wait_for(lambda: state() == "Held", 10, "Held in the page")
        current = driver.find_element(By.CSS_SELECTOR, "#state-diagram g.current")
        assert current.get_attribute("data-state") == "Held"
        unhold = driver.find_element(By.CSS_SELECTOR, 'button[data-command="Unhold"]')
        wait_for(unhold.is_enabled, 5, "Unhold enabled in Held")
        assert not hold.is_enabled()

        show(driver, "maps")
        placed = lambda: len(driver.find_elements(  # noqa: E731
            By.CSS_SELECTOR, '#wafer-map rect[data-state="placed"]'))
        wait_for(lambda: driver.find_elements(By.CSS_SELECTOR, "#wafer-map rect"), 10,
                 "the wafer map drawn")
        held_placed = placed()  # may be 0: Hold came before the first unit
        assert held_placed == demo.status()["counters"]["placed"]
        show(driver, "cameras")
        top = driver.find_element(By.ID, "cam-top")
        seq = lambda: int(top.get_attribute("data-seq") or 0)  # noqa: E731
        time.sleep(0.5)  # a few refreshes of the view
        held_seq = seq()  # may be 0: Hold came before the cycle's first grab

        show(driver, "station")
        unhold.click()
        wait_for(lambda: "Unhold accepted" in driver.find_element(By.ID, "message").text, 10,
                 "the page's answer to Unhold")
        assert demo.wait_state({"Unholding", "Execute", "Completing", "Complete"}, 20)
        show(driver, "cameras")
        wait_for(lambda: seq() > held_seq, 30, "a new top-camera frame after Unhold",
                 diagnose=demo.diagnosis)
        assert driver.execute_script("return arguments[0].naturalWidth", top) == 800
        info = driver.find_element(By.ID, "cam-top-info")
        assert "grabbed" in info.text
        time.sleep(2.5)  # the page counts the view's refreshes over the last 2 s
        found = re.search(r"view refreshed ([\d.]+)/s", info.text)
        assert found, info.text
        rate = float(found.group(1))
        print(f"top view refreshed {rate:.1f}/s in the page")
        assert rate >= 5.0, info.text
        show(driver, "maps")
        wait_for(lambda: placed() > held_placed, 60, "a new placed die in the wafer map",
                 diagnose=demo.diagnosis)
        errors = [e for e in driver.get_log("browser") if e["level"] == "SEVERE"]
        assert errors == [], errors
        shots = screenshot_pages(driver, tmp_path / "pages", settle_s=0.3)
        assert [p.stem for p in shots] == list(PAGES)
        assert all(p.stat().st_size > 10_000 for p in shots)

        # the station stays up after the demo job: the next recipe is started in the page
        job = lambda: demo.status()["job"] or {}  # noqa: E731
        wait_for(lambda: demo.status()["state"] == "Complete" and job().get("status")
                 == "complete", 120, "the demo job complete", diagnose=demo.diagnosis)
        show(driver, "job")

        def click_start() -> bool:
            # found again on each try: the recipe table is redrawn as the job's events arrive,
            # and a button found before a redraw is stale (the click then never happened)
            start = driver.find_element(By.CSS_SELECTOR,
                                        'button[data-start="after-demo-4.toml"]')
            if not start.is_enabled():
                return False
            start.click()
            return True

        wait_for(click_start, 10, "Start of the recipe clicked, enabled in Complete")
        wait_for(lambda: "start after-demo-4.toml accepted" in
                 driver.find_element(By.ID, "message").text, 20, "the page's answer to Start")
        wait_for(lambda: job().get("job_id") == "after-demo-4"
                 and job().get("status") == "complete" and demo.status()["state"] ==
                 "Complete", 180, "the recipe's job complete", diagnose=demo.diagnosis)
        assert job()["die_count"] == 4 and demo.status()["counters"]["placed"] == 4
        info = driver.find_element(By.ID, "job-info")
        wait_for(lambda: info.get_attribute("data-job") == "after-demo-4"
                 and info.get_attribute("data-status") == "complete", 10,
                 "the page shows the recipe's job complete")
        driver.save_screenshot(str(tmp_path / "pages" / "job-second.png"))
    finally:
        driver.quit()
        demo.stop()
