"""``ssgmt dashboard`` in a real browser: the daemon on the simulated rig, the dashboard process,
headless Chromium. The traces fill, the state reads "running", a fault injected with the daemon's
debug command shows as the banner; with two daemons (axes x and z) the page's axis picker watches
the other one and its axis strip shows both. Screenshots go to the test's tmp_path (the README's
docs/img/dashboard.png comes from ``python scripts/dashboard_screenshot.py``).

Marked ``browser`` (not in the default run): ``pytest -m browser tests/system/test_dashboard_browser.py``.
"""

from __future__ import annotations

import time

import pytest

from daemon_harness import Running, nodeid, record, sim_config
from dashboard_harness import DashboardProcess, chrome, missing_browser

pytestmark = pytest.mark.browser
_why = missing_browser()
if _why:
    pytest.skip(f"no browser to drive: {_why}", allow_module_level=True)


def _wait(pred, timeout_s: float, what: str, interval_s: float = 0.1):
    end = time.monotonic() + timeout_s
    last = None
    while time.monotonic() < end:
        last = pred()
        if last:
            return last
        time.sleep(interval_s)
    raise AssertionError(f"{what}: not within {timeout_s:g} s (last: {last!r})")


def _try(fn) -> bool:
    try:
        fn()
        return True
    except Exception:
        return False


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("dash-browser")
    ds = []
    for name in ("x", "z"):
        cfg = sim_config(tmp / name)
        cfg["loop"]["max_consecutive_misses"] = 20000  # Chromium starting on a shared 2-core machine
        cfg["daemon"]["axis"] = name
        if name == "z":
            cfg["loop"]["rate_hz"] = 200  # a second loop two cores can hold beside the browser
        ds.append(Running(tmp / name, config=cfg))
    d, dz = ds
    dash = DashboardProcess(d.cfg_path, tmp, d.env, "--config", str(dz.cfg_path))
    drv = chrome(tmp / "chrome-profile")
    d.other = dz
    yield d, dash, drv
    drv.quit()
    dash.stop()
    for x in ds:
        x.stop()


PROBE = """
const d = window.ssgmtDashboard, $ = (i) => document.getElementById(i);
return d ? {state: $("state").textContent, points: d.points(), updates: d.updates(),
            banner: !$("fault-banner").hidden, fault: $("fault-text").textContent,
            events: $("events").textContent, controls: !$("controls").hidden,
            readonly: !$("readonly").hidden, drawMs: d.drawMs(), axis: d.axis(),
            picker: $("axis").value, strip: $("axes").textContent, stripShown: !$("axes").hidden} : null;
"""


def test_live_traces_then_the_fault_banner(stack, request, tmp_path):
    d, dash, drv = stack
    c = d.client
    if c.status()["state"] == "fault":  # a stall of the shared machine, not this test's fault
        _wait(lambda: _try(c.reset), 10, "reset of an earlier fault")
    c.arm()
    c.track({"kind": "sine", "amplitude_um": 15, "frequency_hz": 2, "offset_um": 45})
    drv.get(dash.url)  # the token URL: exchanged for the cookie, redirected to /
    assert "token=" not in drv.current_url
    probe = lambda: drv.execute_script(PROBE) or {}  # noqa: E731
    _wait(lambda: probe().get("state") == "running", 30, "the banner reads running")
    p = _wait(lambda: (lambda p: p if p["points"] > 300 else None)(probe()), 30, "the traces hold data")
    assert p["axis"] == "x" and p["picker"] == "x"  # the first --config's axis, by default
    # read-only by default: no operator controls on the page
    assert not p["controls"] and p["readonly"] and not p["banner"]
    time.sleep(3.0)  # a few periods of the sine on screen, histograms filled
    t0 = time.monotonic()
    c.call("debug_fault", fault={"kind": "over_temperature", "duration_s": 0.3}, timeout_s=10)
    p = _wait(lambda: (lambda p: p if p["banner"] and p["fault"] else None)(probe()), 15, "the fault banner")
    seen_s = time.monotonic() - t0
    assert "thermal.over_temperature" in p["fault"] and p["state"] == "fault"
    _wait(lambda: "thermal.over_temperature" in probe()["events"], 5, "the fault event in the log")
    time.sleep(1.0)  # the fall to 0 A on screen
    drv.save_screenshot(str(tmp_path / "dashboard-fault.png"))
    assert (tmp_path / "dashboard-fault.png").stat().st_size > 10_000
    # nothing refused by the Content-Security-Policy: the page has no inline script or style
    csp = [e["message"] for e in drv.get_log("browser") if "Content Security Policy" in e["message"]]
    assert csp == []
    record(
        "dashboard",
        "fault latched while a browser watches",
        nodeid(request),
        f"banner `FAULT LATCHED {p['fault']}` shown {seen_s:.2f} s after the debug_fault command; "
        f"state reads fault; no CSP violation in the console",
        banner_s=round(seen_s, 3),
    )


def test_the_axis_picker_watches_the_other_daemon_and_the_strip_shows_both(stack, tmp_path):
    from selenium.webdriver.support.ui import Select

    d, dash, drv = stack
    dz = d.other
    if "token=" in drv.current_url or not drv.current_url.startswith(dash.base):
        drv.get(dash.url)
    probe = lambda: drv.execute_script(PROBE) or {}  # noqa: E731
    _wait(lambda: probe().get("stripShown"), 15, "the axes strip (two axes)")
    Select(drv.find_element("id", "axis")).select_by_value("z")
    p = _wait(lambda: (lambda p: p if p.get("axis") == "z" else None)(probe()), 15, "axis z watched")
    want_z = dz.client.status()["state"]
    p = _wait(
        lambda: (lambda p: p if p["state"] == want_z and p["points"] > 50 else None)(probe()),
        30,
        "z's traces",
    )
    assert p["picker"] == "z" and "x:" in p["strip"] and "z:" in p["strip"]
    want_x = d.client.status()["state"]
    _wait(lambda: f"x: {want_x}" in probe()["strip"], 10, f"the strip shows x {want_x}")
    drv.save_screenshot(str(tmp_path / "dashboard-axis-z.png"))
    drv.find_element("css selector", "#axes button[data-axis='x']").click()
    _wait(lambda: probe().get("axis") == "x", 15, "back to axis x by its button")
