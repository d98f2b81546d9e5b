"""Render docs/dashboard.png: the real stack in a scenario, a robot on its way, in chromium.

    .venv/bin/python scripts/dashboard-screenshot.py [--scenario S3] [--task 0] [--out docs/dashboard.png]

Starts a loopback Zenoh router (in this process), ``services.sim``, ``services.fuzzy``,
``services.planner``, ``services.policy --method dwa`` and ``python -m dashboard`` on free
ports, opens the page, sends robot 0 to its task goal through the API, waits until it has
driven ``--fraction`` of its path (at most ``--drive-s`` seconds), and saves a screenshot of the dashboard in headless /usr/bin/chromium (see
scripts/setup-browser.sh). Every process it started is stopped at the end.
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from services.common.bus import open_router  # noqa: E402
from services.sim.scenario import load_scenario  # noqa: E402

CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]
TOKEN = secrets.token_urlsafe(24)  # this run's operator token (dashboard/auth.py: >= 24 characters)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def request(url: str, body: dict | None = None) -> dict:
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(url, data=data, headers={"Authorization": f"Bearer {TOKEN}",
                                                          "Content-Type": "application/json"})
    with urllib.request.urlopen(req, timeout=5) as resp:
        return json.loads(resp.read())


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scenario", default="S3")
    p.add_argument("--task", type=int, default=0)
    p.add_argument("--drive-s", type=float, default=40.0, help="[s] the longest drive before the shot")
    p.add_argument("--fraction", type=float, default=0.45, help="path fraction done at the shot")
    p.add_argument("--out", default=str(ROOT / "docs" / "dashboard.png"))
    p.add_argument("--width", type=int, default=1440)
    p.add_argument("--height", type=int, default=900)
    args = p.parse_args()
    from playwright.sync_api import sync_playwright

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = open_router(endpoint)
    port, api_port = free_port(), free_port()
    api = f"http://127.0.0.1:{api_port}/api/v1"
    logs = Path(os.environ.get("TMPDIR", "/tmp")) / "swervenav-screenshot"
    logs.mkdir(exist_ok=True)
    services = {
        "sim": ["services.sim", "--scenario", args.scenario, "--task", str(args.task)],
        "fuzzy": ["services.fuzzy", "--robot-id", "0"],
        "planner": ["services.planner", "--scenario", args.scenario],
        "policy": ["services.policy", "--method", "dwa"],
        "dashboard": ["dashboard", "--scenario", args.scenario, "--robots", "1", "--port", str(port),
                      "--api-port", str(api_port), "--token", TOKEN, "--log-level", "WARNING"],
    }
    procs = []
    try:
        for name, argv in services.items():
            with open(logs / f"{name}.log", "wb") as log:
                procs.append(subprocess.Popen([sys.executable, "-m", *argv, "--connect", endpoint], cwd=ROOT,
                                              stdout=log, stderr=subprocess.STDOUT, start_new_session=True))
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            try:
                alive = {a["service"] for a in request(f"{api}/health")["alive"]}
                if {"sim", "fuzzy", "planner", "policy"} <= alive and request(f"{api}/robots/0")["pose"]:
                    break
            except OSError:
                pass
            time.sleep(0.5)
        else:
            raise SystemExit(f"the stack did not come up; logs in {logs}")
        goal = load_scenario(args.scenario).tasks[args.task].goal
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path="/usr/bin/chromium", args=CHROMIUM_ARGS)
            page = browser.new_page(viewport={"width": args.width, "height": args.height})
            page.goto(f"http://127.0.0.1:{port}")
            page.wait_for_selector("#swervenav-mode", timeout=60_000)
            for button in page.locator(".mantine-Notification-root button").all():
                button.click(force=True)
            page.get_by_role("tab", name="Status").click(force=True)
            page.screenshot()  # the first screenshot of a page is slow in software WebGL: not the real one
            request(f"{api}/robots/0/goal", {"x": goal[0], "y": goal[1]})
            deadline = time.monotonic() + args.drive_s
            while time.monotonic() < deadline:  # until the robot is about half way
                progress = request(f"{api}/robots/0")["progress"] or {}
                if (progress.get("fraction") or 0.0) >= args.fraction:
                    break
                time.sleep(0.5)
            Path(args.out).parent.mkdir(parents=True, exist_ok=True)
            page.screenshot(path=args.out)
            browser.close()
        print(f"saved {args.out}; robot 0: {request(f'{api}/robots/0')['progress']}")
    finally:
        for proc in procs:
            try:
                os.killpg(proc.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
        for proc in procs:
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
        router.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
