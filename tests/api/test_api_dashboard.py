"""The dashboard in a real headless browser (Debian's chromium + chromedriver, driven by Selenium).

The page is served by uvicorn on 127.0.0.1 from an app on the stub run manager. Checked: it loads
without console errors, shows a submitted run with a live progress bar (updated without a page
reload), the run's stress-strain curves and its det Q plot with unstable points marked, and links
to dask's dashboard.

Skips, with the reason, when the browser is not installed (CI installs it: .ci/run).
"""

from __future__ import annotations

import os
import shutil
import time

import httpx
import pytest
from conftest import AUTH, TOKEN, load_spec, wait_for
from stub_manager import StubManager

CHROMIUM = "/usr/bin/chromium"
CHROMEDRIVER = "/usr/bin/chromedriver"
DASK_LINK = "http://127.0.0.1:8787/status"


def _missing() -> str | None:
    if not (os.path.exists(CHROMIUM) and os.access(CHROMIUM, os.X_OK)):
        return f"{CHROMIUM} not installed (apt-get install chromium chromium-driver)"
    if not (os.path.exists(CHROMEDRIVER) and os.access(CHROMEDRIVER, os.X_OK)):
        return f"{CHROMEDRIVER} not installed (apt-get install chromium-driver)"
    try:
        import selenium  # noqa: F401
    except ImportError:
        return "selenium is not installed (pip install -e '.[test]')"
    return None


# A local run without a browser skips these tests and says why; CI (.ci/run sets
# RVEFARM_REQUIRE_BROWSER=1 after installing chromium) fails instead of skipping.
if os.environ.get("RVEFARM_REQUIRE_BROWSER") == "1" and _missing() is not None:
    raise RuntimeError(f"RVEFARM_REQUIRE_BROWSER=1 but {_missing()}")
pytestmark = pytest.mark.skipif(_missing() is not None, reason=f"local run without a browser: {_missing()}")


@pytest.fixture
def browser(tmp_path):
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    os.environ.setdefault("SE_OFFLINE", "true")  # never let Selenium Manager look for a browser online
    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for arg in (
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--disable-dev-shm-usage",
        "--window-size=1400,1100",
        f"--user-data-dir={tmp_path / 'profile'}",
    ):
        opts.add_argument(arg)
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(
        service=Service(CHROMEDRIVER, log_output=str(tmp_path / "chromedriver.log")), options=opts
    )
    driver.set_page_load_timeout(30)
    try:
        yield driver
    finally:
        driver.quit()
        shutil.rmtree(tmp_path / "profile", ignore_errors=True)


def _attr(driver, css, name):
    from selenium.webdriver.common.by import By

    els = driver.find_elements(By.CSS_SELECTOR, css)
    return els[0].get_attribute(name) if els else None


@pytest.mark.slow
def test_dashboard_shows_live_progress_and_detq(browser, make_app, live_server, tmp_path):
    from selenium.webdriver.common.by import By

    manager = StubManager(step_s=0.25)
    app = make_app(manager, token=TOKEN, poll_interval_s=0.5, dask_dashboard=DASK_LINK)
    with live_server(app) as server:
        spec = load_spec("biaxial-smooth-small", steps=12)
        r = httpx.post(f"{server.url}/runs", json=spec, headers=AUTH, timeout=10)
        assert r.status_code == 202, r.text
        run_id = r.json()["id"]

        browser.get(server.url + "/")
        browser.execute_script("window.__noReload = 1;")
        row = f'tr[data-run="{run_id}"]'
        wait_for(lambda: browser.find_elements(By.CSS_SELECTOR, row), 15, "the run's row in the table")

        # live progress: the bar moves while the page stays the same page
        first = int(_attr(browser, f"{row} [role=progressbar]", "aria-valuenow"))
        wait_for(
            lambda: int(_attr(browser, f"{row} [role=progressbar]", "aria-valuenow") or 0) > first,
            15,
            "the progress bar to advance",
        )
        wait_for(
            lambda: browser.find_element(By.CSS_SELECTOR, f"{row} .status").text == "finished",
            20,
            "the run to show as finished",
        )
        assert browser.execute_script("return window.__noReload") == 1, "the page reloaded"
        assert _attr(browser, f"{row} [role=progressbar]", "aria-valuenow") == "100"  # percent of the load

        # the selected run's plots: curves, and det Q per Gauss point with unstable points marked
        assert browser.find_element(By.ID, "run-detail").is_displayed()
        assert run_id in browser.find_element(By.ID, "detail-id").text
        n_gp = 4 * spec["mesh"]["nx"] * spec["mesh"]["ny"]
        wait_for(
            lambda: _attr(browser, "#plot-detq", "data-points") == str(n_gp * 13),
            10,
            "the det Q plot of every step and Gauss point",
        )
        assert _attr(browser, "#plot-detq", "data-series") == str(n_gp)
        assert int(_attr(browser, "#plot-detq", "data-marked")) > 0, "no unstable point marked"
        assert int(_attr(browser, "#plot-stress", "data-points")) > 0
        assert int(_attr(browser, "#plot-volume", "data-points")) > 0
        assert int(_attr(browser, "#plot-pq", "data-points")) > 0

        # the specimen at the last committed step: its elements, its unstable points marked
        wait_for(lambda: _attr(browser, "#plot-specimen", "data-step") == "12", 10, "the specimen at the last step")
        assert _attr(browser, "#plot-specimen", "data-elements") == str(spec["mesh"]["nx"] * spec["mesh"]["ny"])
        assert int(_attr(browser, "#plot-specimen", "data-unstable")) > 0
        # the slider shows an earlier step (no point unstable there yet), another field
        browser.execute_script(
            "const s = document.getElementById('spec-step'); s.value = 3; s.dispatchEvent(new Event('input'));"
        )
        wait_for(lambda: _attr(browser, "#plot-specimen", "data-step") == "3", 10, "the specimen at step 3")
        assert _attr(browser, "#plot-specimen", "data-unstable") == "0"
        browser.execute_script(
            "const f = document.getElementById('spec-field'); f.value = 'E_v'; f.dispatchEvent(new Event('change'));"
        )
        assert _attr(browser, "#plot-specimen", "data-field") == "E_v"
        # a click on a Gauss point draws its DEM cell's force chains (the stub: 16 discs, 32 contacts)
        browser.execute_script(
            "const c = document.getElementById('plot-specimen'), r = c.getBoundingClientRect();"
            "const p = JSON.parse(c.dataset.places)[2];"
            "c.dispatchEvent(new MouseEvent('click', {clientX: r.left + p[0], clientY: r.top + p[1], bubbles: true}));"
        )
        wait_for(lambda: _attr(browser, "#plot-cell", "data-contacts") == "32", 10, "the Gauss point's cell")
        assert browser.find_element(By.ID, "cell-box").is_displayed()
        assert _attr(browser, "#plot-cell", "data-discs") == "16" and _attr(browser, "#plot-cell", "data-step") == "3"
        # the geotechnical convention: compression positive
        browser.find_element(By.ID, "compression-positive").click()
        assert "compression positive" in browser.find_element(By.ID, "caption-stress").text
        browser.save_screenshot(str(tmp_path / "dashboard-specimen.png"))

        link = browser.find_element(By.ID, "dask-link")
        assert link.is_displayed() and link.get_attribute("href") == DASK_LINK
        browser.save_screenshot(str(tmp_path / "dashboard.png"))

        # scripts come from the package only
        srcs = [s.get_attribute("src") for s in browser.find_elements(By.TAG_NAME, "script")]
        assert srcs and all(s.startswith(server.url + "/static/") for s in srcs), srcs

        time.sleep(1.2)  # two more polls after the end: still no error
        errors = [e for e in browser.get_log("browser") if e["level"] == "SEVERE"]
        assert not errors, errors


@pytest.mark.slow
def test_dashboard_resumes_a_failed_run_with_solver_changes(browser, make_app, live_server):
    """A failed run's row has a resume button; its prompt takes the solver changes (JSON), and the
    run goes on to finished (the stub fails a run named fail-* at step 2 and finishes it when resumed)."""
    from selenium.webdriver.common.by import By

    manager = StubManager(step_s=0.05)
    calls = []
    real_resume = manager.resume

    def resume(run_id, solver=None):
        calls.append((run_id, solver))
        return real_resume(run_id, solver)

    manager.resume = resume
    app = make_app(manager, poll_interval_s=0.3)
    with live_server(app) as server:
        spec = load_spec("biaxial-smooth-small", steps=6)
        spec["name"] = "fail-then-resume"
        run_id = httpx.post(f"{server.url}/runs", json=spec, timeout=10).json()["id"]
        browser.get(server.url + "/")
        row = f'tr[data-run="{run_id}"]'
        wait_for(
            lambda: browser.find_elements(By.CSS_SELECTOR, f"{row} button.resume"), 15, "the failed run's resume button"
        )
        status = f"return document.querySelector('{row} .status').textContent"
        assert browser.execute_script(status) == "failed"
        # the table is redrawn at every poll: click the button that is there now, after this call returns
        browser.execute_script(f"setTimeout(() => document.querySelector('{row} button.resume').click(), 0)")
        prompt = wait_for(lambda: browser.switch_to.alert, 5, "the resume prompt")
        prompt.send_keys('{"max_cutbacks": 4}')
        prompt.accept()
        wait_for(lambda: browser.execute_script(status) == "finished", 20, "the resumed run to show as finished")
        assert calls == [(run_id, {"max_cutbacks": 4})]
        assert not browser.find_elements(By.CSS_SELECTOR, f"{row} button.resume")
        errors = [e for e in browser.get_log("browser") if e["level"] == "SEVERE"]
        assert not errors, errors
