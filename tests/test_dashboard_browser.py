"""The viser dashboard in a real browser: Debian chromium driven by playwright.

A loopback Zenoh router, the real stack (``services.sim``, ``services.fuzzy``,
``services.planner``, ``services.policy --method dwa``: one robot in S1, real time) or,
where those services are not installed, the real fuzzy service in :class:`FakeStack` (a
kinematic sim, planner and policy around it), a real ``python -m dashboard`` process, and
headless chromium (SwiftShader WebGL, no GPU). The test checks, through the page:

- the page loads and the 3-D canvas renders (a screenshot that is not blank);
- before it signs in, the page's teleop keys do nothing; it signs in with the operator
  token (its own sign-in box);
- the teleop keys and sliders set the twist, and holding DRIVE (the dead-man) drives it
  through the fuzzy (the robot moves; the mode label follows: sideways LM, spin RM);
  let go, the teleop stream is zero within the hold's refresh;
- a click on the floor publishes a goal and the robot drives towards it;
- the e-stop publishes EStop and zero teleop commands, and the robot stops;
- a second browser, open all along and not signed in, sees the same fleet (robot 0 and
  its e-stop) and cannot release the e-stop;
- the driving browser leaves while holding DRIVE, the second stays: the robot stops.

Screenshots go to ``test-artifacts/``. The browser is /usr/bin/chromium (installed by
``scripts/setup-browser.sh``; never ``playwright install``).
"""

from __future__ import annotations

import importlib.util
import io
import math
import time
from contextlib import contextmanager
from pathlib import Path

import httpx
import pytest

from services.common import msgs
from services.common.bus import open_session
from services.common.msgs import CmdVel, EStop, Goal

from conftest import Processes
from dashboard_harness import AUTH, ROOT, TOKEN, FakeStack, Recorder, start_dashboard, stop_process, wait_for

pytestmark = pytest.mark.slow

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]
ARTIFACTS = ROOT / "test-artifacts"
VIEWPORT = {"width": 1024, "height": 700}  # SwiftShader stays interactive at this size
SERVICES = ("sim", "fuzzy", "planner", "policy")
REAL_STACK = all(importlib.util.find_spec(f"services.{s}.service") is not None for s in SERVICES)

playwright_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed (pip install '.[test]')")
if not CHROMIUM.exists():
    pytest.skip(f"{CHROMIUM} is missing: run scripts/setup-browser.sh (apt-get install chromium)",
                allow_module_level=True)


@contextmanager
def robot_stack(endpoint: str, tmp: Path):
    """The real services for robot 0 in S1 (task 0, real time), or the fake stand-in."""
    if not REAL_STACK:
        with FakeStack(endpoint, start=(8.5, 16.85, 0.88)) as fake:  # S1 task 0's start
            yield "fake"
        return
    procs = Processes(tmp)
    try:
        procs.service("sim", "services.sim", endpoint, "--scenario", "S1", "--task", "0")
        procs.service("fuzzy", "services.fuzzy", endpoint, "--robot-id", "0")
        procs.service("planner", "services.planner", endpoint, "--scenario", "S1")
        procs.service("policy", "services.policy", endpoint, "--method", "dwa")
        yield "real"
    finally:
        procs.stop()


@pytest.fixture(scope="module")
def world(zenoh_router, tmp_path_factory):
    """(api url, ui url, recorder of robot 0's keys) with the stack and the dashboard running."""
    tmp = tmp_path_factory.mktemp("browser")
    with robot_stack(zenoh_router, tmp):
        proc, api, ui = start_dashboard(zenoh_router, tmp, robots=1, extra=("--no-shadows", "--rate-hz", "4"))
        session = open_session(mode="client", connect=(zenoh_router,))
        rec = Recorder(session, "swervenav/0/*")
        try:
            wait_for(lambda: {"sim", "fuzzy"} <= {a["service"] for a in health(api)["alive"]}
                     and robot(api)["pose"], timeout=40.0)
            yield api, ui, rec
        finally:
            rec.close()
            session.close()
            stop_process(proc)


def health(api: str) -> dict:
    return httpx.get(f"{api}/health", timeout=5.0).json()


def robot(api: str) -> dict:
    return httpx.get(f"{api}/robots/0", timeout=5.0).json()


def canvas_is_rendered(png: bytes, box: dict) -> tuple[bool, str]:
    """The scene part (``box``) of a page screenshot is not blank: many colours and real
    contrast (a blank WebGL canvas is one colour)."""
    from PIL import Image

    img = Image.open(io.BytesIO(png)).convert("RGB")
    img = img.crop((int(box["x"]), int(box["y"]), int(box["x"] + box["width"]), int(box["y"] + box["height"])))
    img = img.resize((200, 130))
    colours = len(set(img.tobytes()[i:i + 3] for i in range(0, 3 * 200 * 130, 3)))
    lo, hi = zip(*img.getextrema())
    contrast = max(h - lo_ for lo_, h in zip(lo, hi))
    return colours > 40 and contrast > 80, f"{colours} colours, contrast {contrast}"


def mode_of(page) -> str:
    return page.locator("#swervenav-mode").get_attribute("data-mode") or ""


def scene_box(page, full: bool = False) -> dict:
    """The largest canvas (the 3-D scene); without ``full`` only the part left of the GUI panel."""
    box = page.evaluate("""() => {
        const c = [...document.querySelectorAll('canvas')].sort((a, b) => b.width * b.height - a.width * a.height)[0];
        const r = c.getBoundingClientRect();
        return {x: r.x, y: r.y, width: r.width, height: r.height};
    }""")
    if not full:
        box["width"] *= 0.6  # the GUI panel floats over the right of the canvas
    return box


def slider_row(page, label: str):
    """The GUI row of a viser slider: its label, Mantine slider and number input."""
    return page.locator(f"xpath=//label[normalize-space()='{label}']/ancestor::div"
                        f"[contains(@class,'mantine-Flex-root')][1]")


TIMES: list[tuple[str, float]] = []  # (step, seconds since the browser started)
DEADMAN: list[float] = []  # [s] from letting go of DRIVE to the first zero teleop command


def slider_value(page, label: str) -> float:
    return float(slider_row(page, label).locator("input").last.input_value() or 0.0)


def sign_in(page, token: str) -> None:
    """Type the token into this page's own sign-in box and wait for the role."""
    box = page.locator("xpath=//label[normalize-space()='Token']/ancestor::div"
                       "[contains(@class,'mantine-Flex-root')][1]").locator("input").first
    box.fill(token)
    page.get_by_role("button", name="Sign in").click(force=True)
    page.get_by_text("signed in: operator").wait_for(timeout=30_000)
    page.evaluate("document.activeElement && document.activeElement.blur()")


@contextmanager
def holding(page, name: str):
    """Hold a button down (the mouse over it, pressed) for the body of the ``with``."""
    page.get_by_role("button", name=name).hover(force=True)
    page.mouse.down()
    try:
        yield
    finally:
        page.mouse.up()


def press_keys_until(page, presses: tuple[str, ...], ok, attempts: int = 3) -> None:
    """Press hotkeys (from zero: "k" first) until ``ok()``; chromium under load has lost a press."""
    for attempt in range(attempts):
        page.evaluate("document.activeElement && document.activeElement.blur()")
        page.keyboard.press("k")
        for k in presses:
            page.keyboard.press(k)
        try:
            wait_for(ok, timeout=3.0)
            return
        except AssertionError:
            if attempt == attempts - 1:
                raise


def close_notifications(page) -> None:
    """Close viser's notifications (the software-WebGL warning) so they do not cover the scene."""
    for button in page.locator(".mantine-Notification-root button").all():
        try:
            button.click(timeout=2_000, force=True)
        except playwright_api.Error:
            pass


def mark(name: str, t0: float) -> None:
    TIMES.append((name, round(time.monotonic() - t0, 1)))


def shot(page, name: str, t0: float) -> bytes:
    # The first screenshot waits for SwiftShader's first full frame (shaders compiled on the
    # CPU): 0.5 s on a quiet machine, 20-30 s on two loaded cores; later ones take 0.1-0.5 s.
    png = page.screenshot(path=str(ARTIFACTS / f"dashboard-{name}.png"), timeout=120_000)
    mark(name, t0)
    return png


def test_dashboard_in_chromium(world):
    api, ui, rec = world
    ARTIFACTS.mkdir(exist_ok=True)
    t_start = time.monotonic()
    teleop, estop = msgs.key("0", "teleop"), msgs.key("0", "estop")
    with playwright_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport=VIEWPORT)
            page.goto(ui)
            other = browser.new_page(viewport={"width": 320, "height": 240})  # a second browser, small
            other.goto(ui)
            page.wait_for_selector("#swervenav-mode", timeout=30_000)
            TIMES.append(("page", round(time.monotonic() - t_start, 1)))
            wait_for(lambda: mode_of(page) in msgs.MODE_NAMES, timeout=15.0)  # the fuzzy's mode arrived
            close_notifications(page)
            mark("mode", t_start)
            time.sleep(1.0)  # let the first frames of the scene land
            mark("sleep", t_start)
            png = shot(page, "1-loaded", t_start)
            ok, why = canvas_is_rendered(png, scene_box(page))
            assert ok, f"the 3-D canvas looks blank: {why}"

            # Not signed in: the teleop keys set nothing.
            page.evaluate("document.activeElement && document.activeElement.blur()")
            rec.clear()
            page.keyboard.press("j")
            time.sleep(0.5)
            assert slider_value(page, "vy [m/s]") == 0.0 and not [m for m in rec.of(teleop, CmdVel) if m.vy > 0]
            sign_in(page, TOKEN)
            close_notifications(page)
            mark("signed-in", t_start)

            # Teleop with the keyboard: J J (vy +0.14 m/s), then hold DRIVE: lateral mode, the robot moves.
            pose0 = robot(api)["pose"]
            press_keys_until(page, ("j", "j"), lambda: slider_value(page, "vy [m/s]") > 0.1)
            with holding(page, "DRIVE (hold)"):
                cmd = wait_for(lambda: [m for m in rec.of(teleop, CmdVel) if m.vy > 0.1], timeout=15.0)[-1]
                assert cmd.source == "teleop" and cmd.vx == 0.0 and cmd.vy == pytest.approx(0.14, abs=0.01)
                wait_for(lambda: mode_of(page) == "LM", timeout=10.0)
                wait_for(lambda: math.dist((pose0["x"], pose0["y"]),
                                           (robot(api)["pose"]["x"], robot(api)["pose"]["y"])) > 0.05, timeout=15.0)
                shot(page, "2-teleop-lateral", t_start)
            let_go = time.monotonic()
            wait_for(lambda: (m := rec.of(teleop, CmdVel)) and m[-1].vy == 0.0, timeout=2.0)
            DEADMAN.append(time.monotonic() - let_go)

            # Teleop with a slider: K (zero), then wz to its limit (End on the slider), hold DRIVE: rotation mode.
            page.keyboard.press("k")
            thumb = slider_row(page, "wz [rad/s]").locator("[role=slider]")
            thumb.focus()
            thumb.press("End")
            page.locator("body").click(position={"x": 5, "y": 5}, force=True)  # leave the slider
            rec.clear()
            with holding(page, "DRIVE (hold)"):
                cmd = wait_for(lambda: [m for m in rec.of(teleop, CmdVel) if m.wz > 0.3], timeout=15.0)[-1]
                assert (cmd.vx, cmd.vy) == (0.0, 0.0) and cmd.wz == pytest.approx(0.32)
                wait_for(lambda: mode_of(page) == "RM", timeout=10.0)
                yaw0 = robot(api)["pose"]["yaw"]
                wait_for(lambda: abs(math.remainder(robot(api)["pose"]["yaw"] - yaw0, math.tau)) > 0.1, timeout=15.0)
                shot(page, "3-teleop-spin", t_start)
            let_go = time.monotonic()
            wait_for(lambda: (m := rec.of(teleop, CmdVel)) and m[-1].wz == 0.0, timeout=2.0)
            DEADMAN.append(time.monotonic() - let_go)
            page.keyboard.press("k")

            # A click on the floor sets a goal and the robot drives to it. The camera follows the
            # robot (seen from the south, at the canvas centre; the GUI panel covers the right),
            # so a click left of the centre lands west of it, along its aisle.
            page.get_by_role("tab", name="World").click(force=True)
            page.get_by_text("Camera follows the robot").click(force=True)
            mark("follow", t_start)
            time.sleep(1.5)
            rec.clear()
            box = scene_box(page, full=True)
            cx, cy = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
            goal = None
            for dx, dy in ((-0.2, 0.0), (-0.25, 0.0), (-0.15, 0.0), (-0.2, -0.04), (-0.2, 0.04), (-0.3, 0.0)):
                # A refused click leaves a notification at the top left, over the next clicks'
                # spot on the canvas: close them first (a stale camera's clicks land on shelves).
                close_notifications(page)
                page.mouse.click(cx + dx * box["width"], cy + dy * box["height"])
                try:
                    goal = wait_for(lambda: rec.of(msgs.key("0", "goal"), Goal), timeout=1.0)[-1]
                except AssertionError:
                    continue
                if math.dist((goal.x, goal.y), (robot(api)["pose"]["x"], robot(api)["pose"]["y"])) > 1.5:
                    break
            assert goal is not None, "no click on the floor produced a goal"
            mark("clicked", t_start)
            status = wait_for(lambda: (r := robot(api))["goal"] and r["progress"] and r)
            assert status["goal"]["id"] == goal.id and status["operator"]["control"] == "auto"
            d0 = status["progress"]["distance_to_goal"]
            mark("status", t_start)
            wait_for(lambda: robot(api)["progress"]["distance_to_goal"] < d0 - 0.3, timeout=20.0)
            shot(page, "4-goal", t_start)

            # E-stop: EStop engaged, zero teleop commands only, and the robot stops.
            page.get_by_role("tab", name="Drive").click(force=True)
            rec.clear()
            page.get_by_role("button", name="E-STOP (space)").click(force=True)
            mark("estop-click", t_start)
            assert wait_for(lambda: rec.of(estop, EStop))[0].engaged
            page.wait_for_selector("#swervenav-estop", timeout=30_000)
            mark("estop-banner", t_start)
            time.sleep(0.3)
            rec.clear()
            wait_for(lambda: sum(map(abs, robot(api)["twist"].values())) < 0.02, timeout=5.0)
            mark("stopped", t_start)
            pose_a = robot(api)["pose"]
            time.sleep(0.6)
            pose_b = robot(api)["pose"]
            assert math.dist((pose_a["x"], pose_a["y"]), (pose_b["x"], pose_b["y"])) < 0.01
            zeros = rec.of(teleop, CmdVel)
            assert len(zeros) >= 10 and all((m.vx, m.vy, m.wz) == (0.0, 0.0, 0.0) for m in zeros)
            refused = httpx.post(f"{api}/robots/0/goal", json={"x": 3.0, "y": 1.8}, headers=AUTH, timeout=5.0)
            mark("refused", t_start)
            assert refused.status_code == 409
            shot(page, "5-estop", t_start)
            # The second browser shows the same fleet: robot 0, its e-stop. It is not signed in:
            # its Release does nothing (the attack released a latched e-stop this way).
            other.wait_for_selector("#swervenav-estop", timeout=30_000)
            assert other.locator("#swervenav-mode").get_attribute("data-robot") == "0"
            other.get_by_role("button", name="Release e-stop").dispatch_event("click")
            time.sleep(1.0)
            assert not [m for m in rec.of(estop, EStop) if not m.engaged], "an unsigned browser released the e-stop"
            assert robot(api)["estop"] is True
            mark("second-browser", t_start)
            page.get_by_role("button", name="Release e-stop").click(force=True)
            wait_for(lambda: [m for m in rec.of(estop, EStop) if not m.engaged], timeout=5.0)

            # The driving browser leaves while it holds DRIVE; the second stays open: the robot stops.
            page.get_by_role("tab", name="Drive").click(force=True)
            press_keys_until(page, ("i", "i"), lambda: slider_value(page, "vx [m/s]") > 0.2)
            rec.clear()
            btn = page.get_by_role("button", name="DRIVE (hold)")
            btn.hover(force=True)
            page.mouse.down()
            wait_for(lambda: [m for m in rec.of(teleop, CmdVel) if m.vx > 0.2], timeout=15.0)
            page.close()
            left = time.monotonic()
            wait_for(lambda: (m := rec.of(teleop, CmdVel)) and m[-1].vx == 0.0, timeout=2.0)
            DEADMAN.append(time.monotonic() - left)
            wait_for(lambda: sum(map(abs, robot(api)["twist"].values())) < 0.02, timeout=5.0)
            assert other.locator("#swervenav-mode").get_attribute("data-robot") == "0"  # still watching
        finally:
            browser.close()
    print("browser steps [s since launch]:", " ".join(f"{n}={t}" for n, t in TIMES))
    print("dead-man: teleop zero after letting go of DRIVE (or leaving) [s]:", " ".join(f"{t:.2f}" for t in DEADMAN))
    # The dashboard expires a command 0.5 s after the last refresh; the rest is the browser
    # noticing the mouse-up (a software-rendered page on loaded cores is slow to).
    assert max(DEADMAN) < 1.5
