"""The operator console in a real browser against a running simulated system.

Processes: the installed joint_controller and task_sequencer (use_sim_time) and exo_sim's
sim_node (lockstep), and the console node from the source tree (`python -m
exo_bringup.console_node`, the code of the `operator_console` console script). Headless
Debian chromium, driven by playwright, clicks the page; the effect is checked on the ROS
side by a listener of the test's own (its executor spins in a thread, so arrival times are
taken while the browser is being driven):
  - the page loads, plots at >= 20 frames/s and does not fall behind (frame lag, newest
    sample against the newest ControllerState), with a second page and a page that stopped
    reading (peers/console_stalled_client.py) connected;
  - the controller and gravity selectors change the controller's mode (ControllerState),
    asmc is refused with the controller's reason shown on the page;
  - a gain field sets the controller's parameter (read back over GetParameters), an
    out-of-range value is refused with the reason on the page and nothing changes;
  - start and cancel of a task (TaskStatus running, then canceled), phase and progress shown;
  - the e-stop button latches zero torque (JointCommand efforts all 0, safety_state estop)
    while the task runs and the plots stream; reset releases it;
  - both pages show the same state; stale data is shown as stale when the plant stops;
  - other sites cannot act: a foreign Origin, a rebinding Host (HTTP, WebSocket, and in the
    browser), an iframe on a foreign page, a cross-site form post are refused;
  - tick labels are exact for every range (the formatter, and the labels drawn).
The page's screenshot is written to the test's log folder, and to docs/console.png when
EXO_UPDATE_SCREENSHOTS=1 (so a test run leaves the tree as it was).

The simulator runs in lockstep: on this 2-core machine, shared with other jobs, the
realtime mode let the controller fall behind 500 Hz and the arm trip the velocity limit
(seen while writing this test); lockstep makes the run independent of load, and the console
sees the same topics either way.
"""

from __future__ import annotations

import collections
import json
import math
import os
import re
import socket
import sys
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest

from browserutil import chromium, text, wait_text
from rosutil import PEERS, TAKE_LIMIT, Process, python_module

pytestmark = pytest.mark.ros

ROOT = Path(__file__).resolve().parent.parent
INSTALL = ROOT / "install"
DOCS = ROOT / "docs"
WEB = ROOT / "src" / "exo_bringup" / "web"  # the checked-out page (the install tree may be older)
CHILD_ENV = {"PYTHONPATH": os.pathsep.join([str(ROOT / "src" / "exo_bringup"), os.environ.get("PYTHONPATH", "")])}
JOINTS = ("shoulder_abduction", "shoulder_flexion", "elbow_flexion")
VIEWPORT = {"width": 1360, "height": 860}
PUBLISH_RATE_HZ = 30.0
#: Required in the page (task statement): plots redrawn at least this often.
MIN_FPS = 20.0
#: A lockstep simulator, its controller and the sequencer run as fast as the CPU lets them;
#: at normal priority they take the CPU the browser under test needs. Hardware or a
#: realtime simulator use a fixed share; a lower priority makes the lockstep system use
#: only what is left, which is what it would use in real time.
NICE = ["nice", "-n", "5"]
#: The controller's watchdog runs on the wall clock; a lockstep simulator at low priority on
#: a busy machine sometimes takes longer than the default 0.1 s for one step (seen here).
WATCHDOG_S = 0.5


class Listener:
    """The test's ROS side: records what the system publishes, with wall-clock arrival times.

    The two 500 Hz topics are taken by a polling thread every 5 ms from a node that is never
    spun (the console's own technique): a Python callback per message would cost this
    process a third of a core, taken from the browser being measured. Arrival times are
    therefore known to 5 ms. Services and the task status go through an executor thread.
    """

    POLL_S = 0.005

    def __init__(self):
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import QoSProfile, ReliabilityPolicy

        from exo_msgs.msg import ControllerState, GloveState, JointCommand, TaskStatus

        self.rclpy = rclpy
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node("console_test_listener", context=self.context)
        self.poller = rclpy.create_node("console_test_poller", context=self.context, start_parameter_services=False)
        self.lock = threading.Lock()
        self.states = collections.deque(maxlen=5000)  # (t, controller, gravity, safety, effort, stamp, max |dq|)
        self.commands = collections.deque(maxlen=5000)  # (t, effort)
        self.status = collections.deque(maxlen=500)  # (t, task, state, phase, progress)
        self.glove = collections.deque(maxlen=500)  # (t, state)
        qos = QoSProfile(depth=200, reliability=ReliabilityPolicy.RELIABLE)
        self._state_sub = self.poller.create_subscription(ControllerState, "/exo/controller_state", print, qos)
        self._command_sub = self.poller.create_subscription(JointCommand, "/exo/joint_commands", print, qos)

        def on_status(m):
            with self.lock:
                self.status.append((time.time(), m.task, m.state, m.phase, m.progress))

        def on_glove(m):
            with self.lock:
                self.glove.append((time.time(), m.state))

        self.node.create_subscription(TaskStatus, "/exo/task/status", on_status, 10)
        self.node.create_subscription(GloveState, "/exo/glove/state", on_glove, 10)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self.executor.spin, daemon=True)
        self.thread.start()
        self._polling = True
        self.poll_thread = threading.Thread(target=self._poll, daemon=True)
        self.poll_thread.start()

    def _poll(self):
        while self._polling:
            now = time.time()
            rows_s, rows_c = [], []
            # bounded (rosutil.TAKE_LIMIT): rows taken are handed on every pass, also while
            # this thread takes fewer than arrive
            for _ in range(TAKE_LIMIT):
                taken = self._state_sub.handle.take_message(self._state_sub.msg_type, False)
                if taken is None:
                    break
                m = taken[0]
                s = m.header.stamp
                rows_s.append(
                    (
                        now,
                        m.controller,
                        m.gravity,
                        m.safety_state,
                        tuple(m.effort),
                        s.sec + s.nanosec * 1e-9,
                        max(map(abs, m.velocity), default=0.0),
                    )
                )
            for _ in range(TAKE_LIMIT):
                taken = self._command_sub.handle.take_message(self._command_sub.msg_type, False)
                if taken is None:
                    break
                rows_c.append((now, tuple(taken[0].effort)))
            with self.lock:
                self.states.extend(rows_s)
                self.commands.extend(rows_c)
            time.sleep(self.POLL_S)

    def close(self):
        self._polling = False
        self.poll_thread.join(timeout=2.0)
        self.executor.shutdown(timeout_sec=1.0)
        self.thread.join(timeout=2.0)
        self.poller.destroy_node()
        self.node.destroy_node()
        self.rclpy.try_shutdown(context=self.context)

    def wait(self, rows_name: str, predicate, timeout: float, since: float = 0.0):
        """First recorded row (arrived after `since`, wall s) satisfying predicate, or None."""
        deadline = time.monotonic() + timeout
        while True:
            with self.lock:
                rows = list(getattr(self, rows_name))
            for row in rows:
                if row[0] >= since and predicate(row):
                    return row
            if time.monotonic() > deadline:
                return None
            time.sleep(0.02)

    def at_rest(self, max_speed: float, window_s: float):
        """Data time (s) of the newest state when every joint moved slower than max_speed
        (rad/s) through the last window_s of data time (not a pendulum's turning point), else None."""
        with self.lock:
            rows = list(self.states)[-2000:]
        if not rows or rows[-1][5] - rows[0][5] < window_s:
            return None
        recent = [r for r in rows if r[5] >= rows[-1][5] - window_s]
        return rows[-1][5] if all(r[6] < max_speed for r in recent) else None

    def latest(self, rows_name: str):
        with self.lock:
            rows = getattr(self, rows_name)
            return rows[-1] if rows else None

    def call(self, srv_type, name: str, request, timeout: float = 5.0):
        client = self.node.create_client(srv_type, name)
        try:
            assert client.wait_for_service(timeout_sec=timeout), f"{name} not available"
            done = threading.Event()
            future = client.call_async(request)
            future.add_done_callback(lambda _f: done.set())
            assert done.wait(timeout), f"{name} did not answer"
            return future.result()
        finally:
            self.node.destroy_client(client)

    def gains(self) -> dict:
        from rcl_interfaces.srv import GetParameters

        names = [f"{j}.{g}" for j in JOINTS for g in ("k1", "k2", "rho", "lambda")]
        r = self.call(GetParameters, "/joint_controller/get_parameters", GetParameters.Request(names=names))
        return {n: v.double_value for n, v in zip(names, r.values, strict=True)}


def _wait_for(predicate, timeout: float, what: str, diagnose=lambda: ""):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}\n{diagnose()}")


@pytest.fixture(scope="module")
def system(tmp_path_factory):
    logs = tmp_path_factory.mktemp("console_logs")
    procs = {}
    listener = Listener()

    def diagnose() -> str:
        return "\n".join(f"--- {p.name}\n{p.output()[-2500:]}" for p in procs.values())

    try:
        procs["controller"] = Process(
            [
                *NICE,
                INSTALL / "exo_control/lib/exo_control/joint_controller",
                "--ros-args",
                "-p",
                "use_sim_time:=true",
                "-p",
                f"watchdog_timeout_s:={WATCHDOG_S}",
            ],
            "joint_controller",
            logs,
        )
        procs["sequencer"] = Process(
            [*NICE, INSTALL / "exo_planning/lib/exo_planning/task_sequencer", "--ros-args", "-p", "use_sim_time:=true"],
            "task_sequencer",
            logs,
        )
        procs["console"] = Process(
            python_module(
                "exo_bringup.console_node",
                "--ros-args",
                "-p",
                "port:=0",
                "-p",
                f"publish_rate_hz:={PUBLISH_RATE_HZ}",
                "-p",
                "plot_window_s:=10.0",
                "-p",
                "plot_sample_rate_hz:=100.0",
                "-p",
                f"web_dir:={WEB}",
            ),
            "operator_console",
            logs,
            env=CHILD_ENV,
        )
        procs["sim"] = Process(
            [
                *NICE,
                INSTALL / "exo_sim/lib/exo_sim/sim_node",
                "--ros-args",
                "-p",
                "mode:=lockstep",
                "-p",
                "autostart:=false",
            ],
            "exo_sim",
            logs,
        )
        node = listener.node
        # Start stepping only once the controller answers states: else the arm goes limp.
        _wait_for(
            lambda: node.count_publishers("/exo/joint_commands") >= 1 and node.count_subscribers("/joint_states") >= 1,
            30.0,
            "the controller to join",
            diagnose,
        )
        from std_srvs.srv import Trigger

        assert listener.call(Trigger, "/exo/sim/start", Trigger.Request(), timeout=30.0).success
        port = int(
            _wait_for(
                lambda: re.search(r"operator console on http://127\.0\.0\.1:(\d+)/", procs["console"].output()),
                30.0,
                "the console to listen",
                diagnose,
            ).group(1)
        )
        _wait_for(lambda: listener.latest("states"), 20.0, "controller states", diagnose)

        def console_ready():
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/api/state", timeout=5) as r:
                state = json.loads(r.read())
            return state["gains_known"] and all(state["services"].values()) and state["services"]

        _wait_for(console_ready, 20.0, "the console to see every service", diagnose)
        yield {
            "port": port,
            "url": f"http://127.0.0.1:{port}/",
            "listener": listener,
            "procs": procs,
            "diagnose": diagnose,
            "logs": logs,
        }
    finally:
        for name in ("sim", "console", "sequencer", "controller"):
            if name in procs:
                procs[name].stop()
        listener.close()


@pytest.fixture(scope="module")
def browser():
    with chromium() as b:
        yield b


@pytest.fixture(scope="module")
def pages(system, browser):
    """Two pages on the console (two operators, or a laptop and a tablet)."""
    opened = []
    errors = []
    for _ in range(2):
        page = browser.new_page(viewport=VIEWPORT)
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(system["url"])
        opened.append(page)
    for page in opened:
        page.wait_for_function(
            "document.getElementById('conn').textContent === 'connected' && "
            "document.getElementById('data').textContent.startsWith('data live')",
            timeout=20000,
        )
    yield opened
    assert not errors, f"errors in the page: {errors}"
    for page in opened:
        page.close()


def stats(page) -> dict:
    return page.evaluate("() => JSON.parse(JSON.stringify(window.consoleStats))")


# --- the HTTP surface ----------------------------------------------------------------------------
def test_http_surface_serves_the_page_and_refuses_other_sites(system):
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    url = system["url"]
    with urllib.request.urlopen(url, timeout=5) as r:
        assert r.headers["Content-Type"].startswith("text/html") and b"E-STOP" in r.read()
    for path in ("../setup.py", "nothing", "web/app.js"):
        with pytest.raises(urllib.error.HTTPError) as exc:
            urllib.request.urlopen(url + path, timeout=5)
        assert exc.value.code == 404
    with urllib.request.urlopen(url + "api/state", timeout=5) as r:
        state = json.loads(r.read())
    assert state["type"] == "state" and state["services"]["set_mode"] and state["services"]["execute_task"]
    assert state["gains_known"] and state["gains"]["shoulder_flexion"]["k1"] == 18.0  # Table II
    # Another web site open in the operator's browser cannot command the robot.
    with pytest.raises(InvalidStatus) as exc:
        connect(f"ws://127.0.0.1:{system['port']}/ws/control", origin="http://evil.example", open_timeout=5)
    assert exc.value.response.status_code == 403
    request = urllib.request.Request(url + "api/estop", method="POST", headers={"Origin": "http://evil.example"})
    with pytest.raises(urllib.error.HTTPError) as exc:
        urllib.request.urlopen(request, timeout=5)
    assert exc.value.code == 403
    with pytest.raises(urllib.error.HTTPError) as exc:
        urllib.request.urlopen(url + "api/estop", timeout=5)  # GET: no side effects over GET
    assert exc.value.code == 405
    # DNS rebinding: a foreign name that resolves to 127.0.0.1 is refused for every request,
    # even when Origin matches Host.
    rebound = f"rebind.example:{system['port']}"
    for path, method in (("", "GET"), ("api/state", "GET"), ("api/estop", "POST")):
        headers = {"Host": rebound, "Origin": f"http://{rebound}"}
        request = urllib.request.Request(url + path, method=method, headers=headers)
        with pytest.raises(urllib.error.HTTPError) as exc:
            urllib.request.urlopen(request, timeout=5)
        assert exc.value.code == 403 and b"rebind.example" in exc.value.read(), path
    with socket.create_connection(("127.0.0.1", system["port"]), timeout=5) as sock:
        with pytest.raises(InvalidStatus) as exc:
            connect(f"ws://{rebound}/ws/control", sock=sock, origin=f"http://{rebound}", open_timeout=5)
    assert exc.value.response.status_code == 403
    # No other site may frame the page.
    with urllib.request.urlopen(url, timeout=5) as r:
        assert r.headers["Content-Security-Policy"] == "frame-ancestors 'none'"
        assert r.headers["X-Frame-Options"] == "DENY"
    time.sleep(0.2)
    assert system["listener"].latest("states")[3] == "ok"  # none of that stopped the robot


def test_a_foreign_page_can_neither_frame_the_console_nor_post_an_estop(system, browser):
    """In the browser: a page of another site (served by playwright's router at its own
    origin) puts the console in an iframe and submits a form to /api/estop; Chromium resolves
    rebind.example to 127.0.0.1 (CHROMIUM_ARGS), as a rebinding DNS server would."""
    url = system["url"]
    foreign = (
        "<!doctype html><title>foreign</title>"
        f'<iframe id="f" src="{url}"></iframe>'
        f'<form id="p" method="post" action="{url}api/estop"></form>'  # no fields: an empty body
    )
    page = browser.new_page(viewport=VIEWPORT)
    try:
        page.route("http://attacker.example/**", lambda route: route.fulfill(body=foreign, content_type="text/html"))
        page.goto("http://attacker.example/")
        frame = page.frame_locator("#f")
        page.wait_for_function("() => document.getElementById('f').contentWindow !== null")
        page.wait_for_load_state("load")
        framed = next(f for f in page.frames if f is not page.main_frame)
        assert framed.url != url and not framed.url.startswith(url), framed.url  # blocked: Chromium's error page
        assert frame.locator("#estop").count() == 0
        with page.expect_navigation():
            page.evaluate("() => document.getElementById('p').submit()")
        assert "refused: cross-origin request from 'http://attacker.example'" in page.content()
        response = page.goto(f"http://rebind.example:{system['port']}/")
        assert response.status == 403 and "rebind.example" in page.content()
    finally:
        page.close()
    assert system["listener"].latest("states")[3] == "ok"  # the robot was never e-stopped


def test_tick_labels_are_exact_for_every_range(system, pages):
    """tickLabel (web/app.js) against an exact decimal rendering of k * m * 10^e, for the
    steps niceStep gives (m = 1, 2, 5) from 1e-5 to 1e4, and for ticks accumulated as the
    drawing loop does (v += step); then the labels the page draws on its canvas parse as the
    grid they label."""
    import numpy as np

    page = pages[0]

    def exact(n: int, e: int) -> str:
        if n == 0:
            return "0"
        if e >= 0:
            return str(n * 10**e)
        digits = str(abs(n)).rjust(-e + 1, "0")
        return ("-" if n < 0 else "") + digits[:e] + "." + digits[e:]

    cases = [(k, m, e) for e in range(-5, 5) for m in (1, 2, 5) for k in range(-7, 8)]
    got = page.evaluate(
        "(cases) => cases.map(([k, m, e]) => tickLabel(k * m * Math.pow(10, e), m * Math.pow(10, e)))", cases
    )
    for (k, m, e), label in zip(cases, got, strict=True):
        assert label == exact(k * m, e), (k, m, e, label)
    accumulated = page.evaluate(
        "() => { const out = []; for (const step of [0.05, 0.2, 20, 50, 500]) {"
        " for (let v = Math.ceil(-123.4 / step) * step, n = 0; n < 12; v += step, n++) out.push([step, tickLabel(v, step)]); }"
        " return out; }"
    )
    for step, label in accumulated:
        assert float(label) / step == pytest.approx(round(float(label) / step), abs=1e-9), (step, label)
        step_decimals = 0 if step >= 1 else len(repr(step).partition(".")[2])
        assert label == "0" or len(label.partition(".")[2]) == step_decimals, (step, label)
    # The page draws each panel's tick labels in a row, lowest first, then its title: every run
    # of numeric texts is one axis, and must be a grid (one constant step). The texts are
    # caught over three redraws after a resize (the axes are drawn again for the new size)
    # only: a wrapped fillText slows Chromium's canvas several-fold.
    page.evaluate(
        """() => {
          const original = CanvasRenderingContext2D.prototype.fillText;
          window.drawnText = [];
          window.restoreFillText = () => { CanvasRenderingContext2D.prototype.fillText = original; };
          CanvasRenderingContext2D.prototype.fillText = function (text, ...rest) {
            window.drawnText.push(String(text));
            return original.call(this, text, ...rest);
          };
        }"""
    )
    draws = stats(page)["draws"]
    page.set_viewport_size({"width": VIEWPORT["width"] - 40, "height": VIEWPORT["height"]})  # new axes layer
    page.wait_for_function("(n) => window.consoleStats.draws >= n + 3", arg=draws, timeout=10000)
    drawn = page.evaluate("() => { window.restoreFillText(); return window.drawnText; }")
    page.set_viewport_size(VIEWPORT)
    axes, run = [], []
    for label in drawn:
        if re.fullmatch(r"-?\d+(\.\d+)?", label):
            run.append(float(label))
        else:
            if len(run) >= 2:
                axes.append(run)
            run = []
    assert len(axes) >= 4, drawn  # four panels per redraw at least
    for axis in axes:
        steps = np.diff(axis)
        assert steps[0] > 0 and np.allclose(steps, steps[0], rtol=1e-9, atol=1e-12), axis


# --- layout ----------------------------------------------------------------------------------------
#: Screens the page must fit without sideways scrolling: a small laptop, a tablet upright on
#: the wheelchair.
SMALL_SCREENS = [{"width": 1024, "height": 768}, {"width": 800, "height": 1280}]

#: Every control, table, badge and title that lies beyond the window's width or sticks out of
#: its card (or the header): what the operator cannot see or reach without scrolling sideways.
CLIPPED_JS = """() => {
  const out = [];
  const W = window.innerWidth;
  for (const el of document.querySelectorAll("button, select, input, canvas, table, .badge, h1, h2")) {
    const r = el.getBoundingClientRect();
    if (r.width === 0 && r.height === 0) continue;  // not shown
    const box = el.closest(".card, header");
    const b = box ? box.getBoundingClientRect() : { left: 0, right: W };
    const name = el.tagName.toLowerCase() + (el.id ? "#" + el.id : "") + (el.name ? "[" + el.name + "]" : "");
    if (r.left < -0.5 || r.right > W + 0.5 || r.left < b.left - 0.5 || r.right > b.right + 0.5)
      out.push(`${name}: ${r.left.toFixed(0)}-${r.right.toFixed(0)} px in ${b.left.toFixed(0)}-${b.right.toFixed(0)} of ${W}`);
  }
  return { clipped: out, scrollWidth: document.documentElement.scrollWidth, innerWidth: W };
}"""


@pytest.mark.parametrize("viewport", SMALL_SCREENS, ids=lambda v: f"{v['width']}x{v['height']}")
def test_the_page_fits_small_screens_without_clipping_a_control(system, browser, viewport):
    page = browser.new_page(viewport=viewport)
    errors = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    try:
        page.goto(system["url"])
        page.wait_for_function(
            "document.getElementById('conn').textContent === 'connected' && "
            "document.querySelectorAll('#gains input').length > 0 && "
            "document.querySelectorAll('#joints tbody tr').length > 0",
            timeout=20000,
        )
        found = page.evaluate(CLIPPED_JS)
        shots = DOCS if os.environ.get("EXO_UPDATE_SCREENSHOTS") == "1" else system["logs"]
        page.screenshot(path=str(shots / f"console-{viewport['width']}x{viewport['height']}.png"), full_page=True)
        # A plot with no area (collapsed, hidden) is skipped: drawImage of a layer with no
        # area throws, and a page error fails the page.
        draws = stats(page)["draws"]
        page.evaluate("() => { document.getElementById('plot').style.display = 'none'; }")
        page.wait_for_function("(n) => window.consoleStats.draws >= n + 3", arg=draws, timeout=10000)
        page.evaluate("() => { document.getElementById('plot').style.display = ''; }")
        page.wait_for_function("(n) => window.consoleStats.draws >= n + 6", arg=draws, timeout=10000)
    finally:
        page.close()
    assert found["scrollWidth"] <= found["innerWidth"], found  # no sideways scrolling
    assert found["clipped"] == [], found
    assert not errors, errors


# --- joints --------------------------------------------------------------------------------------
#: Anatomical angle - DH angle, deg (docs/interfaces.md, angle conventions): shoulder flexion
#: is 0 with the arm hanging, where theta3 is -90 deg.
ANATOMICAL_MINUS_DH_DEG = {"shoulder_abduction": 0.0, "shoulder_flexion": 90.0, "elbow_flexion": 0.0}


def test_joints_table_shows_anatomical_angles_beside_the_dh_ones(system, pages):
    page, _ = pages
    rows = page.evaluate(
        "() => [...document.querySelectorAll('#joints tbody tr')].map((r) =>"
        " [r.dataset.joint, ...[...r.children].slice(2, 4).map((c) => c.textContent)])"
    )
    assert [r[0] for r in rows] == list(JOINTS)
    for joint, actual, anatomical in rows:
        # both shown to 0.01 deg: rounding each by up to 0.005 deg
        assert float(anatomical) == pytest.approx(float(actual) + ANATOMICAL_MINUS_DH_DEG[joint], abs=0.0101), joint


# --- plots -----------------------------------------------------------------------------------------
def _window(page, seconds: float) -> dict:
    """Rates in the page over one window: redraws, redraws with new samples, frames received,
    the browser's animation frames, and the lag of each frame received (page receive time -
    server send time, ms)."""
    before, t0 = stats(page), time.monotonic()
    page.wait_for_timeout(seconds * 1000)
    after, t1 = stats(page), time.monotonic()
    dt = t1 - t0
    n_frames = after["framesReceived"] - before["framesReceived"]
    lags = sorted(after["lagMs"][-n_frames:]) if n_frames else [float("inf")]
    return {
        "draws": (after["draws"] - before["draws"]) / dt,
        "fresh": (after["drawsWithNewData"] - before["drawsWithNewData"]) / dt,
        "frames": n_frames / dt,
        "raf": (after["animationFrames"] - before["animationFrames"]) / dt,
        "lag_p50": lags[len(lags) // 2],
        "lag_p95": lags[int(0.95 * (len(lags) - 1))],
        "draw_ms": (after["drawMsTotal"] - before["drawMsTotal"]) / max(1, after["draws"] - before["draws"]),
        "samples": after["samplesReceived"],
    }


def test_plots_stream_at_frame_rate_without_falling_behind(system, pages):
    """One 2.5 s window: the server sends at least MIN_FPS frames/s, paced (not the 500 Hz
    data), without queueing them; the page redraws on nearly every animation frame the
    browser gives it that has a new frame to show (a loaded machine gives fewer than MIN_FPS:
    the page must not fall behind them), and holds the system's newest sample."""
    page, other = pages
    stalled = Process(
        [sys.executable, PEERS / "console_stalled_client.py", system["port"]], "stalled_client", system["logs"]
    )
    try:
        _wait_for(lambda: "stalled client connected" in stalled.output(), 10.0, "the stalled client")
        page.wait_for_timeout(1500)  # the stalled client's buffers fill
        best = _window(page, 2.5)
        newest_page_t = page.evaluate("() => window.consoleStats.newestSampleTime")
        newest_ros = system["listener"].latest("states")
        assert stalled.alive()
    finally:
        stalled.stop()
    w = best
    print(
        f"\npage: {w['draws']:.1f} redraws/s ({w['fresh']:.1f} with new samples, browser {w['raf']:.0f} "
        f"animation frames/s), {w['frames']:.1f} frames/s received, frame lag p50 {w['lag_p50']:.1f} ms "
        f"p95 {w['lag_p95']:.1f} ms, mean draw {w['draw_ms']:.2f} ms"
    )
    assert best["frames"] >= MIN_FPS, best
    assert best["frames"] <= PUBLISH_RATE_HZ * 1.5  # paced by the server, not by the 500 Hz data
    # The page redraws on every animation frame that has a new frame to show. A loaded browser
    # gives fewer animation frames than the server sends frames, and delivers frames unevenly:
    # an animation period then holds none with probability exp(-frames/raf) when arrivals are
    # independent of the browser's clock (Poisson; evenly spaced frames do better). The page
    # must redraw at MIN_FPS or on that share of animation frames, less 20 % for the window's
    # edges and for arrivals burstier than Poisson (measured rates: docs/benchmarks.md,
    # "Operator console").
    with_news = best["raf"] * (1.0 - math.exp(-best["frames"] / best["raf"]))
    assert best["draws"] >= min(MIN_FPS, 0.8 * with_news), best
    # The page's own script takes at most half of each animation period (it does not slow the
    # browser down).
    assert best["draw_ms"] < 0.5 * 1000.0 / best["raf"], best
    # Frames are not queued anywhere. A queue makes the lag grow to seconds: the server sends
    # about 30 frames/s; a queue that a starved page drained at one frame per animation frame
    # (8-16/s) would grow by 0.5 s or more per second of the window. Without a queue the page takes a
    # frame when its main thread is free: the slowest p95 measured on this machine kind is 303
    # ms, and 3.9 animation periods (257.5 ms at 15/s; docs/benchmarks.md, "Operator
    # console"). Bound: 400 ms (a third above 303 ms) or 5 animation periods, far below a queue.
    assert best["lag_p95"] < max(400.0, 5 * 1000.0 / best["raf"]), best
    # the page's newest sample is the system's newest state (data time, s): no backlog
    assert abs(newest_page_t - newest_ros[5]) < 0.5, (newest_page_t, newest_ros[5])
    # the other page received the same history
    assert other.evaluate("() => window.consoleStats.samplesReceived") > 0.8 * best["samples"]


# --- control mode ----------------------------------------------------------------------------------
def test_mode_selectors_switch_the_controller_and_show_the_refusal(system, pages):
    page, other = pages
    listener = system["listener"]
    t0 = time.time()
    page.select_option("#controller", "smc")
    row = listener.wait("states", lambda r: r[1] == "smc", 10.0, since=t0)
    assert row is not None, system["diagnose"]()
    wait_text(page, "#mode-msg", "controller smc, gravity partial")
    wait_text(page, "#active-mode", "^smc / partial")
    wait_text(other, "#active-mode", "^smc / partial")  # the second page follows
    assert other.locator("#controller").input_value() == "smc"

    t1 = time.time()
    page.select_option("#gravity", "full")
    assert listener.wait("states", lambda r: r[2] == "full" and r[1] == "smc", 10.0, since=t1) is not None
    wait_text(other, "#active-mode", "^smc / full")

    page.select_option("#controller", "asmc")
    msg = wait_text(page, "#mode-msg", "refused")
    assert "regressor" in msg and "active: controller smc" in msg, msg
    page.wait_for_function("document.getElementById('controller').value === 'smc'")  # snaps back
    wait_text(other, "#events", "regressor")  # the refusal is in the shared event log
    time.sleep(0.3)
    assert listener.latest("states")[1] == "smc"
    # The other operator switches back: this page's refusal no longer describes the mode in
    # force, and is cleared.
    other.select_option("#controller", "fsmc")
    other.select_option("#gravity", "partial")
    assert listener.wait("states", lambda r: r[1:3] == ("fsmc", "partial"), 10.0, since=time.time() - 0.1)
    wait_text(page, "#active-mode", "^fsmc / partial")
    wait_text(page, "#mode-msg", "^$")


# --- gains -----------------------------------------------------------------------------------------
def test_gain_fields_set_parameters_and_show_the_refusal(system, pages):
    page, other = pages
    listener = system["listener"]
    field = page.locator("#gain-elbow_flexion-k1")
    assert field.input_value() == "11"  # Table II
    field.fill("12.5")
    field.press("Enter")
    wait_text(page, "#gain-msg", r"elbow_flexion\.k1 = 12\.5$")
    assert listener.gains()["elbow_flexion.k1"] == 12.5
    other.wait_for_function("document.getElementById('gain-elbow_flexion-k1').value === '12.5'")

    field = page.locator("#gain-shoulder_flexion-rho")
    field.fill("500")
    field.press("Enter")
    msg = wait_text(page, "#gain-msg", "refused")
    assert "shoulder_flexion.rho = 500 refused:" in msg and re.search(r"10(\.0)?", msg), msg
    page.wait_for_function("document.getElementById('gain-shoulder_flexion-rho').value === '0.8'")
    assert "refused" not in (field.get_attribute("class") or "")  # back at the value in force
    gains = listener.gains()
    assert gains["shoulder_flexion.rho"] == 0.8 and gains["elbow_flexion.k1"] == 12.5
    field = page.locator("#gain-elbow_flexion-k1")
    field.fill("11")
    field.press("Enter")
    wait_text(page, "#gain-msg", r"elbow_flexion\.k1 = 11$")


# --- task ------------------------------------------------------------------------------------------
def test_task_start_shows_phase_and_cancel_stops_it(system, pages):
    page, other = pages
    listener = system["listener"]
    page.select_option("#task", "drinking")
    # A refused time scale: said in the task card, where the operator acted, and in the
    # shared event log; not under E-STOP.
    estop_msg = text(page, "#estop-msg")
    for bad in ("20", "-1"):
        page.fill("#time-scale", bad)
        page.click("#task-start")
        wait_text(page, "#task-msg", rf"^refused: time_scale: must lie in \[0, .*got {bad}")
        wait_text(other, "#events", rf"refused: time_scale: .*got {bad}")
        assert text(page, "#estop-msg") == estop_msg
    page.fill("#time-scale", "1")
    t0 = time.time()
    page.click("#task-start")
    row = listener.wait("status", lambda r: r[1] == "drinking" and r[2] == "running", 15.0, since=t0)
    assert row is not None, text(page, "#task-msg") + system["diagnose"]()
    wait_text(page, "#task-msg", "task drinking started")
    wait_text(page, "#task-state", "^running \\(drinking\\)")
    wait_text(other, "#task-state", "^running \\(drinking\\)")
    wait_text(page, "#task-phase", r"\(#\d+\)")
    page.wait_for_timeout(3000)  # let the plots show the motion
    # The screenshot goes to the test's log folder; EXO_UPDATE_SCREENSHOTS=1 writes docs/'s.
    shots = DOCS if os.environ.get("EXO_UPDATE_SCREENSHOTS") == "1" else system["logs"]
    page.screenshot(path=str(shots / "console.png"), full_page=True)
    wait_text(page, "#task-progress", r"^[1-9]\d* %|^0 %, [1-9]")  # progress moved
    t1 = time.time()
    page.click("#task-cancel")
    assert listener.wait("status", lambda r: r[2] == "canceled", 10.0, since=t1) is not None
    wait_text(page, "#task-msg", "stop requested")
    wait_text(other, "#task-state", "^canceled")
    assert listener.latest("states")[3] == "ok"  # a cancel is not an e-stop
    # With no task running, the glove can be switched by hand (GloveState 1 closing, 2 closed).
    t2 = time.time()
    page.click("#glove-close")
    wait_text(page, "#glove-msg", "glove close sent")
    assert listener.wait("glove", lambda r: r[1] in (1, 2), 10.0, since=t2) is not None
    wait_text(other, "#glove-state", "^clos")
    page.click("#glove-open")
    assert listener.wait("glove", lambda r: r[1] in (3, 0), 10.0, since=time.time() - 0.05) is not None


# --- e-stop ----------------------------------------------------------------------------------------
def test_estop_latches_zero_torque_while_plots_stream_and_reset_releases(system, pages):
    page, other = pages
    listener = system["listener"]
    t0 = time.time()
    page.click("#task-start")
    assert listener.wait("status", lambda r: r[2] == "running", 15.0, since=t0) is not None
    assert listener.wait("commands", lambda r: any(abs(e) > 1e-6 for e in r[1]), 5.0, since=t0)  # torque on
    page.wait_for_timeout(1000)
    before_click = time.time()
    sent_before = stats(page)["estopsSent"]
    box = page.locator("#estop").bounding_box()
    page.mouse.move(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
    page.mouse.down()
    state = listener.wait("states", lambda r: r[3] == "estop", 5.0, since=before_click)
    assert state is not None, system["diagnose"]()
    page.wait_for_timeout(1200)  # the operator holds the button down for over a second
    page.mouse.up()
    assert stats(page)["estopsSent"] == sent_before + 1  # one press, one e-stop
    pressed = stats(page)["estopPressedAt"]  # the page's pointerdown, wall s
    assert before_click <= pressed <= state[0]
    latency = state[0] - pressed
    # Every command after the latch is zero torque, for as long as we watch.
    page.wait_for_timeout(800)
    with listener.lock:
        after = [r for r in listener.commands if r[0] > state[0] + 0.05]
        states_after = [r for r in listener.states if r[0] > state[0] + 0.05]
    print(f"\ne-stop: press to ControllerState estop {latency * 1e3:.0f} ms; {len(after)} zero commands after")
    assert latency < 1.0
    assert len(after) > 10 and all(e == 0.0 for _, effort in after for e in effort)
    assert states_after and all(r[3] == "estop" and all(e == 0.0 for e in r[4]) for r in states_after)
    assert listener.wait("status", lambda r: r[2] == "aborted", 5.0, since=pressed) is not None
    wait_text(page, "#safety-state", "^estop")
    wait_text(other, "#safety-state", "^estop")
    wait_text(page, "#estop-msg", "e-stop latched")
    wait_text(other, "#task-refusal", "^cannot start: e-stop is active")  # the sequencer's TaskStatus.refusal
    # The same e-stop for scripts (and the page's fallback when its control link is down).
    with urllib.request.urlopen(urllib.request.Request(system["url"] + "api/estop", method="POST"), timeout=5) as r:
        answer = json.loads(r.read())
    assert answer["ok"] and "e-stop latched" in answer["message"], answer
    assert other.locator(".card.safety.latched").count() == 1
    assert page.locator("#reset").is_enabled()
    # The page keeps streaming after the e-stop (the plots show the zero torque).
    frames = stats(page)["framesReceived"]
    page.wait_for_timeout(500)
    assert stats(page)["framesReceived"] > frames + 5

    # With zero torque the arm falls and swings; a reset while it swings trips the velocity
    # limit (a fault, as it should), and at zero torque it takes long to come to rest. The
    # test puts the simulated arm at rest near its hanging pose (where it stays at rest with
    # zero torque; an operator lets the arm settle), then resets from the page.
    from exo_msgs.srv import ResetSim

    near_hanging = ResetSim.Request(name=list(JOINTS), position=[0.0, -math.pi / 2, 0.2])
    assert listener.call(ResetSim, "/exo/sim/reset", near_hanging).success
    _wait_for(lambda: listener.at_rest(0.5, 0.1), 20.0, "the arm at rest", system["diagnose"])
    t1 = time.time()
    page.click("#reset")
    assert listener.wait("states", lambda r: r[3] == "ok", 10.0, since=t1) is not None
    wait_text(page, "#estop-msg", "reset from estop")
    wait_text(other, "#safety-state", "^ok")
    wait_text(other, "#task-refusal", "^$")


# --- stale data ------------------------------------------------------------------------------------
def test_stale_data_is_shown_stale(system, pages):
    """The simulator killed by PID mid-task: the controller keeps publishing (in watchdog),
    yet within 0.5 s (the issue's bound for an operator) the page says the plant is silent:
    the data badge, the plots' overlay, the Joints table and the task card; the plotted lines
    stop where the plant fell silent."""
    page, other = pages
    procs = system["procs"]
    listener = system["listener"]
    t0 = time.time()
    page.click("#task-start")
    assert listener.wait("status", lambda r: r[2] == "running", 15.0, since=t0) is not None
    wait_text(page, "#task-state", "^running")
    wait_text(page, "#data", "^data live")
    t_kill = time.time()
    procs["sim"].popen.kill()
    for p in (page, other):
        wait_text(p, "#data", r"^plant silent \(joint states \d+\.\d s old\)")
        assert p.locator("#plot-stale").is_visible()
        assert p.locator("#joints tbody tr.stale").count() == len(JOINTS)
        wait_text(p, "#task-stall", "^not progressing: plant silent")
    shown = stats(page)["dataStaleSince"] - t_kill  # the page's own wall time at the change
    print(f"\nplant killed: the page said so after {shown * 1e3:.0f} ms")
    assert 0.0 < shown < 0.5
    # The lines stop: the controller's watchdog states move data time on, the drawn lines do
    # not follow them (0.5 s and then 1 s of data time past the lines' end).
    page.wait_for_function(
        "() => { const s = window.consoleStats;"
        " return s.linesEndAt !== null && s.newestSampleTime > s.linesEndAt + 0.5; }",
        timeout=10000,
    )
    end = stats(page)["linesEndAt"]
    page.wait_for_function("(end) => window.consoleStats.newestSampleTime > end + 1.0", arg=end, timeout=10000)
    assert stats(page)["linesEndAt"] == end
    wait_text(page, "#sources", r"joint_states: STALE")
    procs["controller"].stop()
    wait_text(page, "#data", r"^data stale \(\d")
    wait_text(other, "#data", r"^data stale")
    assert page.locator("#plot-stale").is_visible()
    wait_text(page, "#safety-state", r"\(stale\)$")
    wait_text(page, "#active-mode", r"\(stale\)$")
    # commands now fail with the reason instead of hanging
    page.select_option("#controller", "pd")
    wait_text(page, "#mode-msg", "not available", timeout_s=10.0)
