"""``labflux serve`` in a real browser (headless Chromium driven by selenium): the token refused,
the list, a running simulated run's page updating in place to ``complete`` with its plots, and an
operator step of an emulated hardware run confirmed from the page.

The waits count the run's progress (its process, its journal), never wall seconds; pytest's
timeout is the backstop. They skip, saying why, only where no browser can be had.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import time

import pytest

pytest.importorskip("starlette", reason="labflux[web] is not installed")
webdriver = pytest.importorskip("selenium.webdriver", reason="selenium (the test extra) is not installed")

from conftest import ROOT, labflux_cmd, sigint_default  # noqa: E402
from labflux.store import read_journal  # noqa: E402
from serve_helpers import Server  # noqa: E402

#: Chromium without a sandbox (root, containers), a GPU, or anything that talks to the internet.
CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--disable-dev-shm-usage", "--window-size=1300,1400"]
#: How often a wait looks again [s]; what ends a wait is progress, not a number of looks.
LOOK_S = 0.2
#: Looks a page gets to catch up once the run's process has ended (the page polls every 0.5 s).
CATCH_UP_LOOKS = 150


def _browser_and_driver() -> tuple[str, str] | str:
    browser = next((p for p in map(shutil.which, ("chromium", "chromium-browser", "google-chrome")) if p), None)
    driver = shutil.which("chromedriver")
    if browser is None or driver is None:
        return ("no headless browser here: install Debian's chromium and chromium-driver "
                f"(found browser {browser}, chromedriver {driver})")
    return browser, driver


@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    found = _browser_and_driver()
    if isinstance(found, str):
        pytest.skip(found)
    from selenium.webdriver.chrome.service import Service

    binary, driver = found
    options = webdriver.ChromeOptions()
    options.binary_location = binary
    for flag in [*CHROMIUM_FLAGS, f"--user-data-dir={tmp_path_factory.mktemp('chromium-profile')}"]:
        options.add_argument(flag)
    d = webdriver.Chrome(options=options, service=Service(driver))
    d.set_page_load_timeout(60)
    d.set_script_timeout(30)
    yield d
    d.quit()


def _until(condition, while_alive=None, what: str = ""):
    """Look at ``condition()`` until it is true: as long as ``while_alive`` (a process) runs, and
    then ``CATCH_UP_LOOKS`` more looks; without a process, ``CATCH_UP_LOOKS`` looks. An element
    the page redrew between finding it and using it is a look that found nothing yet."""
    from selenium.common.exceptions import StaleElementReferenceException

    left = CATCH_UP_LOOKS
    while True:
        try:
            value = condition()
        except StaleElementReferenceException:  # the page redrew what was found: look again
            value = None
        if value:
            return value
        if while_alive is None or while_alive.poll() is not None:
            left -= 1
            if left <= 0:
                raise AssertionError(f"never happened: {what}")
        time.sleep(LOOK_S)


def _page(d) -> dict:
    return d.execute_script("const p = window.labfluxPage; return p ? {loaded: p.loaded, updates: p.updates, "
                            "status: p.status, mt: p.plots ? p.plots.mt.data[0].length : 0, "
                            "flux: p.plots ? p.plots.flux.data[0].length : 0} : null;")


@pytest.mark.timeout(180)
def test_without_the_token_nothing_shows_and_with_it_the_list_does(browser, finished_run):
    server = Server(finished_run.parent)
    try:
        browser.get(server.base + "/")
        body = browser.find_element("tag name", "body").text
        assert "401" in body and finished_run.name not in browser.page_source
        browser.get(f"{server.base}/runs/{finished_run.name}")
        assert "401" in browser.find_element("tag name", "body").text and "quickstart" not in browser.page_source
        browser.get(server.url)
        assert "token" not in browser.current_url  # the cookie has it now, the address bar not
        rows = _until(lambda: browser.find_elements("css selector", "#runs tbody tr"), what="the list of runs")
        assert len(rows) == 1
        text = rows[0].text
        assert finished_run.name in text and "complete" in text and "4/4" in text and "quickstart" in text
        rows[0].find_element("tag name", "a").click()
        _until(lambda: (_page(browser) or {}).get("status") == "complete", what="the run's page")
        assert browser.find_element("id", "status").text == "complete"
    finally:
        server.close()


@pytest.mark.timeout(300)
def test_a_running_run_updates_in_place_to_complete_with_its_plots(browser, tmp_path):
    served = tmp_path / "runs"
    served.mkdir()
    server = Server(served)
    run = None
    try:
        browser.get(server.url)
        _until(lambda: browser.find_element("id", "live").text == "live", what="the list's stream")
        run = subprocess.Popen(labflux_cmd("run", "quickstart", "--out", served, "--quiet", "--repeats", "1",
                                           "--acquisition-s", "20", "--speed", "4"),
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                               env={**os.environ, "PYTHONPATH": str(ROOT)}, preexec_fn=sigint_default)
        # the new run shows up in the list without reloading it
        row = _until(lambda: browser.find_elements("css selector", "#runs tbody tr a"), run, "the run in the list")
        row[0].click()
        first = _until(lambda: _page(browser), run, "the run's page")
        seen = {first["status"]}
        most_mt = 0

        def complete():
            nonlocal most_mt
            page = _page(browser)
            seen.add(page["status"])
            most_mt = max(most_mt, page["mt"])
            return page if page["status"] == "complete" else None

        last = _until(complete, run, "the page turning complete")
        assert run.wait(60) == 0, run.stderr.read()
        assert "running" in seen, seen  # it was watched while it ran
        assert last["loaded"] == first["loaded"] and last["updates"] > first["updates"]  # in place, no reload
        assert browser.find_element("id", "status").text == "complete"
        # the plots: m(t) with its running fit, Φ of every point against v_max, Γ
        assert len(browser.find_elements("css selector", ".uplot canvas")) == 3
        assert most_mt > 10 and last["flux"] == 4
        assert len(browser.find_elements("css selector", "#points tbody tr")) == 4
        assert "fit t > " in browser.find_element("id", "mt-title").text
        assert "Φ" in browser.find_element("id", "log").text
        assert browser.find_elements("css selector", "#files a")
    finally:
        if run is not None and run.poll() is None:
            run.terminate()
            run.wait(30)
        server.close()


@pytest.mark.timeout(300)
def test_an_operator_step_of_an_emulated_hardware_run_is_confirmed_from_the_page(browser, tmp_path):
    from labflux.sim.emulated_rig import EmulatedRig

    served = tmp_path / "runs"
    served.mkdir()
    with EmulatedRig(time_scale=25.0, seed=4) as emu:
        # a person does the steps (a console prompt), not the emulated operator
        text = re.sub(r'\[operator\]\nmode = "emulator"\nport = "[^"]*"', '[operator]\nmode = "prompt"',
                      emu.rig_toml())
        assert 'mode = "prompt"' in text
        rig = tmp_path / "rig.toml"
        rig.write_text(text)
        server = Server(served, "--allow-operator")
        run = None
        try:
            browser.get(server.url)
            run = subprocess.Popen(labflux_cmd("run", "quickstart", "--backend", "hardware", "--rig", rig, "--out",
                                               served, "--quiet", "--repeats", "1", "--acquisition-s", "10"),
                                   stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                   text=True, env={**os.environ, "PYTHONPATH": str(ROOT)}, preexec_fn=sigint_default)
            run_dir = served / _until(lambda: _open_first_run(browser), run, "the run in the list")
            confirmed = 0
            while run.poll() is None:
                events = read_journal(run_dir)
                done = {e["wait"] for e in events if e["event"] == "operator_confirmed"}
                waiting = [e for e in events if e["event"] == "operator_waiting" and e["wait"] not in done]
                if not waiting:
                    time.sleep(LOOK_S)
                    continue
                step = waiting[-1]
                _until(lambda: _enabled(browser), run, "the confirm button")
                _until(lambda: step["message"] in browser.find_element("id", "operator-message").text,  # noqa: B023
                       run, "the step's words on the page")
                emu.operator.perform(step["operator_step"])  # the person at the rig does the step ...
                _until(lambda: _click(_enabled(browser)), run, "the confirm button clicked")  # ... confirms it
                _until(lambda: step["wait"] in {e["wait"] for e in read_journal(run_dir)  # noqa: B023 - awaited here
                                                if e["event"] == "operator_confirmed"}, run, "the run going on")
                confirmed += 1
            assert run.wait(60) == 0, run.stderr.read()
            events = read_journal(run_dir)
            assert confirmed == len([e for e in events if e["event"] == "operator_waiting"]) >= 1  # the first setup
            by = [(e["by"], e["address"]) for e in events if e["event"] == "operator_confirmed"]
            assert by == [("web", "127.0.0.1")] * confirmed
            assert json.loads((run_dir / "manifest.json").read_text())["status"] == "complete"
            assert not emu.generator.state.output
            _until(lambda: (_page(browser) or {}).get("status") == "complete", what="the page turning complete")
            assert not browser.find_element("id", "operator").is_displayed()
        finally:
            if run is not None and run.poll() is None:
                run.terminate()
                run.wait(30)
            if run is not None:
                run.stdin.close()
            server.close()


def _open_first_run(d) -> str | None:
    """Open the first run of the list; its folder's name (None: no run listed yet)."""
    links = d.find_elements("css selector", "#runs tbody tr a")
    if not links:
        return None
    name = links[0].text
    links[0].click()
    return name


def _click(element) -> bool:
    if element is None:
        return False
    element.click()
    return True


def _enabled(d):
    buttons = d.find_elements("id", "confirm")
    if buttons and buttons[0].is_displayed() and buttons[0].is_enabled():
        return buttons[0]
    return None
