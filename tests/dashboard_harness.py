"""``ssgmt dashboard`` as a process and the headless browser, kept importable as
``dashboard_harness`` for the tests: they live in ssgmt_rt/testing/dashboard.py (the benchmark
uses them too)."""

from ssgmt_rt.testing.dashboard import (  # noqa: F401  (re-exported)
    CHROME_FLAGS,
    CHROMEDRIVER,
    CHROMIUM,
    DashboardProcess,
    chrome,
    missing_browser,
)
