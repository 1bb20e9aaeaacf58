"""``labflux serve``'s pages at a desktop's 1400 × 900 and a phone's 390 × 844, in headless
Chromium (selenium): nothing wider than the screen, the list's columns (flagged too) on the
desktop, each run's status and key numbers on the phone, the plots within the screen's width,
numbers rounded to their precision, and the Φ(v_max) plot one colour per Γ with a legend.

Sizes are the page's own (CSS pixels, the viewport set over the DevTools protocol as a phone
is emulated), never pixels of a picture. Waits count the page's draws; pytest's timeout is
the backstop. They skip, saying why, only where no browser can be had.
"""

from __future__ import annotations

import re
import shutil
import time
from pathlib import Path

import pytest

pytest.importorskip("starlette", reason="labflux[web] is not installed")
webdriver = pytest.importorskip("selenium.webdriver", reason="selenium (the test extra) is not installed")

from conftest import run_labflux  # noqa: E402
from serve_helpers import Server  # noqa: E402
from test_web_browser import CHROMIUM_FLAGS, _browser_and_driver  # noqa: E402

DESKTOP = (1400, 900, False)
PHONE = (390, 844, True)
#: Looks a page gets to draw (every ``LOOK_S``); what ends a wait is the page, not the count.
LOOKS, LOOK_S = 300, 0.1
#: Three Γ at three frequencies (the last no round number) and Φ0, as docs/web_screens.py shows.
PROTOCOL = """\
name = "layout"
description = "three Γ at three frequencies, and Φ0"
seed = 1
acquisition_s = 10
repeats = 1

[[setup]]
hole_diameter_mm = 6.4
grain_diameter_mm = 0.91

[[sweep]]
kind = "unvibrated"

[[sweep]]
kind = "frequency_gamma"
gammas = [2.0, 4.0, 6.0]
frequencies_hz = [15.0, 80.0, 34.64101615137755]
"""


@pytest.fixture(scope="module")
def served(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("served")
    protocol = folder.parent / "layout.toml"
    protocol.write_text(PROTOCOL, encoding="utf-8")
    res = run_labflux("run", protocol, "--out", folder, "--quiet")
    assert res.returncode == 0, res.stderr
    res = run_labflux("run", "quickstart", "--out", folder, "--quiet", "--repeats", "1", "--acquisition-s", "10")
    assert res.returncode == 0, res.stderr
    run = next(p for p in folder.iterdir() if p.name.startswith("layout"))
    shutil.copytree(run, folder / "layout (copy)")  # a run folder renamed by hand
    return folder


@pytest.fixture(scope="module")
def server(served):
    s = Server(served)
    yield s
    s.close()


@pytest.fixture(scope="module")
def browser(tmp_path_factory, server):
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
    d.get(server.url)  # the token into the cookie
    yield d
    d.quit()


def _size(d, width: int, height: int, mobile: bool) -> None:
    d.execute_cdp_cmd(
        "Emulation.setDeviceMetricsOverride",
        {"width": width, "height": height, "deviceScaleFactor": 2 if mobile else 1, "mobile": mobile},
    )
    assert d.execute_script("return window.innerWidth") == width


def _until(condition, what: str):
    for _ in range(LOOKS):
        value = condition()
        if value:
            return value
        time.sleep(LOOK_S)
    raise AssertionError(f"never happened: {what}")


def _list(d, server, size):
    _size(d, *size)
    d.get(server.base + "/")
    return _until(
        lambda: (rows := d.find_elements("css selector", "#runs tbody tr")) and len(rows) == 3 and rows,
        "the list's three rows",
    )


def _run_page(d, server, served, size) -> str:
    _size(d, *size)
    run = next(p for p in served.iterdir() if p.name.startswith("layout-"))
    d.get(f"{server.base}/runs/{run.name}")
    _until(lambda: d.execute_script("return window.labfluxPage && window.labfluxPage.updates > 0"), "the run's page")
    return run.name


def _box(e) -> dict:
    return e.parent.execute_script(
        "const r = arguments[0].getBoundingClientRect(); return {left: r.left, right: r.right, width: r.width};", e
    )


def _page_fits(d) -> None:
    width = d.execute_script("return window.innerWidth")
    assert d.execute_script("return document.documentElement.scrollWidth") <= width, "the page scrolls sideways"


@pytest.mark.timeout(240)
def test_on_a_desktop_every_column_of_the_list_is_on_screen(browser, server):
    rows = _list(browser, server, DESKTOP)
    _page_fits(browser)
    heads = browser.find_elements("css selector", "#runs thead th")
    assert "flagged" in [h.text for h in heads]
    for h in heads:
        assert h.is_displayed() and 0 <= _box(h)["left"] and _box(h)["right"] <= DESKTOP[0], h.text
    for row in rows:
        for cell in row.find_elements("tag name", "td"):
            assert _box(cell)["right"] <= DESKTOP[0]
    quick = next(r for r in rows if "quickstart" in r.text)
    assert quick.find_element("css selector", "td.flagged").text == "none"
    stray = next(r for r in rows if "layout (copy)" in r.text)
    assert "not a labflux run folder" in stray.text and not stray.find_elements("tag name", "a")


@pytest.mark.timeout(240)
def test_on_a_phone_each_run_shows_its_status_and_key_numbers(browser, server):
    rows = _list(browser, server, PHONE)
    _page_fits(browser)
    quick = next(r for r in rows if "quickstart" in r.text)
    for label in ("status", "repeats done", "lab time", "ETA", "flagged"):
        (cell,) = [c for c in quick.find_elements("tag name", "td") if c.get_attribute("data-label") == label]
        assert cell.is_displayed() and _box(cell)["right"] <= PHONE[0] and cell.text.strip(), label
    assert "complete" in quick.text and "4/4" in quick.text and "done" in quick.text
    run_id = quick.find_element("tag name", "a")
    assert run_id.is_displayed() and _box(run_id)["right"] <= PHONE[0]


@pytest.mark.timeout(240)
@pytest.mark.parametrize("size", [DESKTOP, PHONE], ids=["desktop", "phone"])
def test_the_run_page_and_its_plots_fit_the_screen(browser, server, served, size):
    _run_page(browser, server, served, size)
    _page_fits(browser)
    plots = browser.find_elements("css selector", ".uplot")
    assert len(plots) == 3
    for plot in plots:
        box = _box(plot)
        assert (
            plot.is_displayed()
            and box["left"] >= 0
            and box["right"] <= size[0]
            and box["width"] >= 0.5 * min(size[0], 460)
        ), box
    table = browser.find_element("css selector", "#points")
    assert table.is_displayed() and _box(table.find_element("xpath", ".."))["right"] <= size[0]


@pytest.mark.timeout(240)
def test_numbers_are_rounded_to_their_precision(browser, server, served):
    _run_page(browser, server, served, DESKTOP)
    gamma = browser.find_element("id", "gamma-title").text
    assert re.search(r"set 6\.00 at 34\.6 Hz", gamma), gamma
    shown = " ".join(
        browser.find_element("css selector", s).text
        for s in ("#state", "#mt-title", "#flux-title", "#gamma-title", "#points")
    )
    assert not re.search(r"\d\.\d{4,}", shown), re.findall(r"\S*\d\.\d{4,}\S*", shown)
    rows = [r.text.split() for r in browser.find_elements("css selector", "#points tbody tr")]
    assert ["34.6", "6.00", "0.270"] == rows[-1][1:4], rows[-1]


@pytest.mark.timeout(240)
def test_the_flux_plot_gives_each_gamma_its_colour_and_a_legend(browser, server, served):
    _run_page(browser, server, served, DESKTOP)
    legend = [e for e in browser.find_elements("css selector", "#plot-flux .u-legend .u-series") if e.text]
    labels = [e.text for e in legend]  # (the x axis has no line in a legend that is not live)
    assert labels == ["Γ = 2.00", "Γ = 4.00", "Γ = 6.00", "unvibrated (v_max 0)"], labels
    colours = [
        browser.execute_script(
            "return getComputedStyle(arguments[0]).borderColor", e.find_element("css selector", ".u-marker")
        )
        for e in legend
    ]
    assert len(set(colours)) == 4, colours
    data = browser.execute_script("return window.labfluxPage.plots.flux.data")
    assert len(data) == 5 and len(data[0]) == 10
    for series, n in zip(data[1:], (3, 3, 3, 1), strict=True):  # each point in its Γ's series only
        assert sum(y is not None for y in series) == n
