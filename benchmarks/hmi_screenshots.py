"""Screenshots of the operator HMI, taken in headless Chromium against a running ``chipcell demo``.

Run::

    python -m benchmarks.hmi_screenshots --out docs/hmi

It starts ``chipcell demo --time-scale 10 --no-progress --out <tmp>`` as a subprocess (its own
simulator; the API on an ephemeral port through ``CHIPCELL_API_PORT=0``), opens the HMI in
Debian's ``chromium`` through ``chromedriver`` (Selenium), waits for Execute and 13 placed
units, presses Hold in the page, saves one PNG per page while the station is held
(``station.png``, ``cameras.png``, ``alarms.png``, ``production.png``, ``maps.png``,
``quality.png``, ``job.png``), presses Unhold, and stops the demo. ``--demo-out DIR`` keeps
the demo's folder (a valid calibration there is reused). The integration test
``tests/integration/test_hmi_browser.py`` drives the same helpers.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import select
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import urllib.request
from collections.abc import Callable
from pathlib import Path
from typing import Any

PAGES = ("station", "cameras", "alarms", "production", "maps", "quality", "job")
CHROMIUM = "/usr/bin/chromium"
CHROMEDRIVER = "/usr/bin/chromedriver"
_URL = re.compile(r"HMI on (http://\S+?)/? ")


class DemoError(RuntimeError):
    """The demo did not print its HMI URL in time, or exited first (its output is attached)."""


class Demo:
    """``chipcell demo`` as a subprocess in its own process group; :attr:`url` is the HMI's."""

    def __init__(self, out: Path, *args: str, timeout: float = 120.0) -> None:
        exe = shutil.which("chipcell")
        cmd = [exe] if exe else [sys.executable, "-m", "controller.cli"]
        env = {**os.environ, "CHIPCELL_API_PORT": "0", "PYTHONUNBUFFERED": "1"}
        self.out = out
        self.lines: list[str] = []
        self.proc = subprocess.Popen(
            [*cmd, "demo", "--time-scale", "10", "--no-progress", "--out", str(out), *args],
            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
            env=env, start_new_session=True)
        try:
            self.url = self._wait_url(timeout)
        except BaseException:
            self.stop()
            raise

    def _wait_url(self, timeout: float) -> str:
        assert self.proc.stdout is not None
        fd = self.proc.stdout.fileno()
        end = time.monotonic() + timeout
        buf = b""
        while time.monotonic() < end:
            ready, _, _ = select.select([fd], [], [], 0.2)
            if not ready:
                if self.proc.poll() is not None:
                    break
                continue
            chunk = os.read(fd, 65536)
            if not chunk:
                break
            buf += chunk
            *done, rest = buf.split(b"\n")
            buf = rest
            for raw in done:
                line = raw.decode(errors="replace")
                self.lines.append(line)
                found = _URL.search(line + " ")
                if found:
                    self._drain(fd)
                    return found.group(1).rstrip("/")
        raise DemoError("chipcell demo printed no HMI URL within "
                        f"{timeout:g} s; output:\n" + "\n".join(self.lines[-40:]))

    def _drain(self, fd: int) -> None:
        """Keep reading the demo's output in the background (a full pipe would stall it)."""
        import threading

        def run() -> None:
            buf = b""
            while True:
                try:
                    chunk = os.read(fd, 65536)
                except OSError:
                    return
                if not chunk:
                    return
                buf += chunk
                *done, buf = buf.split(b"\n")
                self.lines.extend(x.decode(errors="replace") for x in done)

        threading.Thread(target=run, name="demo-output", daemon=True).start()

    def status(self) -> dict[str, Any]:
        """``GET /status`` with urllib (independent of the browser)."""
        with urllib.request.urlopen(self.url + "/status", timeout=5) as resp:
            doc: dict[str, Any] = json.loads(resp.read())
        return doc

    def diagnosis(self) -> str:
        """The station's state and last faults (from ``/status``), or why the demo is gone."""
        if self.proc.poll() is not None:
            return f"demo exited {self.proc.returncode}: " + " | ".join(self.lines[-6:])
        doc = self.status()
        faults = [f"{f['fault_class']}: {f['message']} -> {f['action']}"
                  for f in doc.get("last_faults") or []]
        return f"station {doc['state']}, faults: {faults[-3:]}"

    def wait_state(self, states: set[str], timeout: float) -> str:
        """Poll ``/status`` until the state is one of ``states``; the last state seen."""
        end = time.monotonic() + timeout
        state = ""
        while time.monotonic() < end:
            state = self.status()["state"]
            if state in states:
                return state
            time.sleep(0.05)
        raise TimeoutError(f"state {state!r} not in {sorted(states)} within {timeout:g} s")

    def stop(self, timeout: float = 20.0) -> int | None:
        """SIGTERM (the demo makes the station safe and stops its simulator), then SIGKILL
        to its process group after ``timeout`` s."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.proc.wait(timeout)
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.proc.pid, signal.SIGKILL)
        try:
            return self.proc.wait(5)
        except subprocess.TimeoutExpired:
            return None
        finally:
            if self.proc.stdout is not None:
                self.proc.stdout.close()


def browser_missing() -> str | None:
    """Why the browser cannot run here (the Debian package to install), or None."""
    if not os.path.exists(CHROMIUM):
        return f"{CHROMIUM} missing: install the Debian package chromium"
    if not os.path.exists(CHROMEDRIVER):
        return f"{CHROMEDRIVER} missing: install the Debian package chromium-driver"
    return None


def make_driver(width: int = 1440, height: int = 1000) -> Any:
    """Headless Chromium (``--headless=new --no-sandbox``) through the system chromedriver."""
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                f"--window-size={width},{height}", "--no-first-run",
                "--disable-extensions", "--disable-background-networking"):
        opts.add_argument(arg)
    driver = webdriver.Chrome(service=Service(executable_path=CHROMEDRIVER), options=opts)
    driver.set_page_load_timeout(30)
    driver.set_script_timeout(30)
    return driver


def wait_for(predicate: Callable[[], Any], timeout: float, what: str,
             period: float = 0.05, diagnose: Callable[[], str] | None = None) -> Any:
    """Poll ``predicate`` until it returns something truthy; TimeoutError naming ``what``
    (and what ``diagnose`` says, e.g. the station's state and last faults)."""
    end = time.monotonic() + timeout
    last: Any = None
    while time.monotonic() < end:
        try:
            last = predicate()
        except Exception as exc:  # a page still rendering
            last = exc
        if last and not isinstance(last, Exception):
            return last
        time.sleep(period)
    why = ""
    if diagnose is not None:
        try:
            why = "; " + diagnose()
        except Exception as exc:
            why = f"; no diagnosis: {exc}"
    raise TimeoutError(f"{what}: not seen within {timeout:g} s (last: {last!r}){why}")


def show(driver: Any, page: str) -> None:
    """Open the HMI tab ``page`` by clicking its link, as an operator would."""
    from selenium.webdriver.common.by import By

    driver.find_element(By.CSS_SELECTOR, f'#tabs a[data-tab="{page}"]').click()
    wait_for(lambda: "active" in driver.find_element(By.ID, f"page-{page}")
             .get_attribute("class"), 5, f"page {page} shown")


def screenshot_pages(driver: Any, folder: Path, settle_s: float = 0.6) -> list[Path]:
    """One PNG per HMI page into ``folder``."""
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for page in PAGES:
        show(driver, page)
        time.sleep(settle_s)  # the page's data request and drawing
        path = folder / f"{page}.png"
        driver.save_screenshot(str(path))
        paths.append(path)
    return paths


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.hmi_screenshots",
                                description=__doc__.splitlines()[0])
    p.add_argument("--out", default="docs/hmi", help="folder for the PNGs (default docs/hmi)")
    p.add_argument("--demo-out", default=None,
                   help="the demo's --out folder (default: a temporary one); a valid "
                   "calibration.json there is reused, as chipcell demo does")
    p.add_argument("--profile", default="ideal", choices=("ideal", "realistic", "harsh"),
                   help="the demo's simulator profile (default ideal)")
    args = p.parse_args(argv)
    missing = browser_missing()
    if missing:
        print(missing, file=sys.stderr)
        return 2
    from selenium.webdriver.common.by import By

    with tempfile.TemporaryDirectory(prefix="hmi-shots-") as tmp:
        demo = Demo(Path(args.demo_out or tmp), "--profile", args.profile)
        driver = make_driver()
        try:
            driver.get(demo.url + "/")
            wait_for(lambda: driver.find_element(By.ID, "state").text == "Execute", 90,
                     "Execute in the page")
            wait_for(lambda: (demo.status()["counters"] or {}).get("placed", 0) >= 13, 90,
                     "13 units placed (a strip index, three x-bar subgroups)",
                     diagnose=demo.diagnosis)
            driver.find_element(By.CSS_SELECTOR, 'button[data-command="Hold"]').click()
            demo.wait_state({"Held"}, 20)
            for path in screenshot_pages(driver, Path(args.out)):
                print(path)
            show(driver, "station")
            driver.find_element(By.CSS_SELECTOR, 'button[data-command="Unhold"]').click()
            demo.wait_state({"Execute", "Completing", "Complete"}, 20)
        finally:
            driver.quit()
            demo.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
