"""``ssgmt dashboard`` as a process for the tests and the benchmark: started on a daemon's config
file, its printed URL (with the token) read from its first line of output."""

from __future__ import annotations

import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

import yaml

CHROMIUM = "/usr/bin/chromium"
CHROMEDRIVER = "/usr/bin/chromedriver"
CHROME_FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
)


class DashboardProcess:
    def __init__(
        self,
        cfg_path: Path,
        workdir: Path,
        env: dict,
        *args: str,
        dashboard: dict | None = None,
        ready_s: float = 30.0,
        nice: int = 0,
    ):
        if dashboard is not None:  # a dashboard: section in the daemon's config file
            cfg = yaml.safe_load(Path(cfg_path).read_text())
            cfg["dashboard"] = dashboard
            cfg_path = workdir / "dashboard.yaml"
            cfg_path.write_text(yaml.safe_dump(cfg, sort_keys=False))
        self.log_path = workdir / "dashboard.log"
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "ssgmt_rt", "dashboard", "--config", str(cfg_path), "--port", "0", *args],
            stdout=subprocess.PIPE,
            stderr=open(self.log_path, "w"),
            env=env,
            text=True,
            preexec_fn=(lambda: os.nice(nice)) if nice else None,
        )
        end = time.monotonic() + ready_s
        line = ""
        while time.monotonic() < end and self.proc.poll() is None:
            r, _, _ = select.select([self.proc.stdout], [], [], 0.2)
            if r:
                line = self.proc.stdout.readline()
                break
        if not line.startswith("ssgmt dashboard: "):
            self.stop()
            raise AssertionError(f"no URL from ssgmt dashboard: {line!r}\n{self.log()}")
        self.url = line.split(": ", 1)[1].strip()
        self.base = self.url.split("/?", 1)[0]
        self.token = self.url.split("token=", 1)[1]

    def log(self) -> str:
        return self.log_path.read_text() if self.log_path.exists() else ""

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        return self.proc.returncode


def chrome(user_data_dir: Path, width: int = 1400, height: int = 1900, nice: int = 0):
    """Headless Debian Chromium through /usr/bin/chromedriver (selenium-manager never runs);
    ``nice``: through a wrapper that starts it at that niceness."""
    os.environ["SE_AVOID_STATS"] = "true"
    os.environ["SE_OFFLINE"] = "true"
    from selenium import webdriver
    from selenium.webdriver.chrome.options import Options
    from selenium.webdriver.chrome.service import Service

    opts = Options()
    opts.binary_location = CHROMIUM
    if nice:
        wrapper = Path(user_data_dir).parent / f"chromium-nice{nice}"
        wrapper.write_text(f'#!/bin/sh\nexec nice -n {nice} {CHROMIUM} "$@"\n')
        wrapper.chmod(0o755)
        opts.binary_location = str(wrapper)
    for flag in CHROME_FLAGS:
        opts.add_argument(flag)
    opts.add_argument(f"--user-data-dir={user_data_dir}")
    opts.add_argument(f"--window-size={width},{height}")
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    return webdriver.Chrome(service=Service(executable_path=CHROMEDRIVER), options=opts)


def missing_browser() -> str | None:
    for p in (CHROMIUM, CHROMEDRIVER):
        if not os.path.exists(p):
            return f"{p} is missing (apt-get install chromium chromium-driver)"
    try:
        import selenium  # noqa: F401
    except ImportError:
        return "selenium is not installed (pip install 'ssgmt-rt[test]')"
    return None
