"""Screenshots of ``labflux serve`` for the docs: the list of runs and a run's page, on a desktop
(1400 × 900) and on a phone (390 × 844), in headless Chromium, into ``docs/img/web-*.png``.

    python docs/web_screens.py [--out docs/img]

It makes its runs in a temporary folder (a simulated run of three Γ at three frequencies and
Φ0, a quick start, and a copy renamed outside the run-id pattern), serves them as a user does,
and drives Debian's chromium and chromium-driver through selenium (the test extra). A page
is captured whole: its viewport stretched to the page's height, its width as given.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

#: The run the pages show: three Γ (one colour each), a frequency that is no round number.
PROTOCOL = """\
name = "web_screens"
description = "three Γ at three frequencies each, and Φ0: what the web view draws"
seed = 1
acquisition_s = 10
repeats = 2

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
#: Window sizes: (name, width, height, device pixel ratio, mobile).
SIZES = [("desktop", 1400, 900, 1, False), ("phone", 390, 844, 2, True)]
#: The tallest page captured [CSS px].
MAX_HEIGHT_PX = 3200
#: Chromium without a sandbox, a GPU, or anything that talks to the internet.
CHROMIUM_FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-dev-shm-usage",
    "--hide-scrollbars",
]


def labflux(*args: str, **kw) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "labflux.cli", *args], capture_output=True, text=True, timeout=600, **kw
    )


def make_runs(served: Path, work: Path) -> Path:
    """The runs shown, under ``served``; the run of three Γ's folder."""
    protocol = work / "web_screens.toml"
    protocol.write_text(PROTOCOL, encoding="utf-8")
    for args in ((str(protocol),), ("quickstart", "--repeats", "1", "--acquisition-s", "10")):
        res = labflux("run", *args, "--out", str(served), "--quiet")
        if res.returncode != 0:
            raise SystemExit(f"web_screens: labflux run {args[0]} failed: {res.stderr.strip()}")
    run = next(p for p in served.iterdir() if p.name.startswith("web_screens"))
    shutil.copytree(run, served / "web_screens (copy)")
    return run


def serve(served: Path) -> tuple[subprocess.Popen, str]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "labflux.cli", "serve", "--port", "0", str(served)],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    assert proc.stdout is not None
    for line in proc.stdout:
        if "?token=" in line:
            return proc, line.strip()
    raise SystemExit("web_screens: labflux serve printed no URL")


def browser(profile: Path):
    try:
        from selenium import webdriver
        from selenium.webdriver.chrome.service import Service
    except ImportError:
        raise SystemExit("web_screens: needs selenium (pip install -e '.[test]')") from None
    found = [shutil.which(n) for n in ("chromium", "chromium-browser", "google-chrome")]
    binary, driver = next((b for b in found if b), None), shutil.which("chromedriver")
    if binary is None or driver is None:
        raise SystemExit("web_screens: needs Debian's chromium and chromium-driver")
    options = webdriver.ChromeOptions()
    options.binary_location = binary
    for flag in [*CHROMIUM_FLAGS, f"--user-data-dir={profile}"]:
        options.add_argument(flag)
    d = webdriver.Chrome(options=options, service=Service(driver))
    d.set_page_load_timeout(60)
    return d


def viewport(d, width: int, height: int, ratio: float, mobile: bool) -> None:
    d.execute_cdp_cmd(
        "Emulation.setDeviceMetricsOverride",
        {"width": width, "height": height, "deviceScaleFactor": ratio, "mobile": mobile},
    )


def until(condition, looks: int = 300, look_s: float = 0.1):
    """``condition()`` once it is true, looking ``looks`` times at most."""
    for _ in range(looks):
        value = condition()
        if value:
            return value
        time.sleep(look_s)
    raise SystemExit("web_screens: the page never drew")


def capture(d, path: Path, width: int, height: int, ratio: float, mobile: bool) -> None:
    """The whole page (up to ``MAX_HEIGHT_PX`` tall) at this width."""
    tall = min(MAX_HEIGHT_PX, max(height, int(d.execute_script("return document.documentElement.scrollHeight"))))
    viewport(d, width, tall, ratio, mobile)
    time.sleep(0.3)  # the plots take the new size (a resize event)
    path.write_bytes(d.get_screenshot_as_png())
    viewport(d, width, height, ratio, mobile)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default=str(Path(__file__).parent / "img"), help="folder of the PNGs (default docs/img)")
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="labflux-web-screens-") as tmp:
        work = Path(tmp)
        served = work / "runs"
        served.mkdir()
        run = make_runs(served, work)
        proc, url = serve(served)
        base = url.partition("/?token=")[0]
        d = browser(work / "profile")
        try:
            d.get(url)  # the token into the cookie
            for name, width, height, ratio, mobile in SIZES:
                viewport(d, width, height, ratio, mobile)
                d.get(base + "/")
                until(lambda: len(d.find_elements("css selector", "#runs tbody tr")) >= 3)
                capture(d, out / f"web-list-{name}.png", width, height, ratio, mobile)
                d.get(f"{base}/runs/{run.name}")
                until(lambda: d.execute_script("return window.labfluxPage && window.labfluxPage.updates > 0"))
                capture(d, out / f"web-run-{name}.png", width, height, ratio, mobile)
                print(f"web_screens: {out}/web-list-{name}.png, {out}/web-run-{name}.png ({width} × {height})")
        finally:
            d.quit()
            proc.terminate()
            proc.wait(10)
    return 0


if __name__ == "__main__":
    sys.exit(main())
