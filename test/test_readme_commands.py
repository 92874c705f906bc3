"""Every command the README and the package and project docs show is run by a test that
checks it succeeds.

The commands are read from the code blocks of README.md, src/*/README.md and docs/*.md
(`readme_commands`), so a command added to any of them without a test fails
`test_every_readme_command_is_run_by_a_test`. Each is in one table:

- RUN_HERE: run by a test of this module, as written or as its short variant (a shorter
  task, fewer trials, a temporary folder; the variant is the test's own command line);
- RUN_ELSEWHERE: run by the named test, as written or as its short variant;
- NOT_RUNNABLE_HERE: the commands of a full ROS 2 Jazzy install on Ubuntu that this machine
  kind cannot run (no apt repository of ROS; the package index has no ros2cli, launch or
  rosbag2 wheels), each with the test that runs what it runs (`ros2 run PKG EXE` executes
  install/PKG/lib/PKG/EXE, which tests start directly).

A command "succeeds" when it exits 0 and leaves what the README says it gives: a report
with a successful verdict, a bag two independent readers open, the experiment's results.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import time
from pathlib import Path

import pytest

from rosutil import ROOT, Process, poll_until, python_module

pytestmark = pytest.mark.ros

README = ROOT / "README.md"
#: Every document whose code blocks show commands to a user.
DOCS = [README, *sorted(ROOT.glob("src/*/README.md")), *sorted(ROOT.glob("docs/*.md"))]
INSTALL = ROOT / "install"
#: First words of the lines of the code blocks that are commands (the data-flow diagram's
#: lines, and code, are not).
PROGRAMS = (
    *("make", "exo", "ros2", "python", "python3", "sudo", "rosdep", "source", ".", ".venv/bin/pip"),
    "operator_console",
)
#: The tasks run here, shortened: a fifth of their length (drinking 13.6 s, eating 12.8 s),
#: the time scale test_emulated_drinking uses on the serial path (at x0.1 the arm's peak
#: speed comes too close to the controller's velocity trip).
TIME_SCALE = 0.2


def readme_commands(text: str) -> list[str]:
    """Each command of the README's indented code blocks, in order, its comment cut off and
    its spaces normalised; a commented-out alternative (`#  ros2 run ...`) counts too."""
    commands, in_block, previous_blank = [], False, True
    for line in text.splitlines():
        if line.startswith("    ") and (in_block or previous_blank):
            in_block = True
            command = line.strip()
            if command.startswith("#"):
                command = command.lstrip("#( ").rstrip(")")
            else:
                command = re.sub(r"\s+#\s.*$", "", command)
            if command.split(" ", 1)[0] in PROGRAMS:
                commands.append(" ".join(command.split()))
        elif line.strip():
            in_block = False
        previous_blank = not line.strip()
    return commands


RUN_HERE = {
    "make setup && . tools/env.sh": "test_make_setup_then_env_is_a_no_op_that_puts_exo_on_the_path",
    "exo run eating --controller pd --gravity full --time-scale 0.5": "test_eating_with_pd_and_full_gravity",
    "exo run drinking --hardware emulated": "test_drinking_through_the_emulated_device",
    "exo run drinking --hardware serial --port /dev/ttyACM0 --mode realtime": "test_drinking_on_a_serial_port",
    "exo analyze runs/*/bag --out runs/summary": "test_analyze_replay_recover_and_export_the_bag",
    "exo replay runs/fsmc-partial/bag --rate 2": "test_analyze_replay_recover_and_export_the_bag",
    "exo bag recover runs/fsmc-partial/bag": "test_analyze_replay_recover_and_export_the_bag",
    "exo export runs/drinking/bag --format mat --out runs/drinking/export": (
        "test_analyze_replay_recover_and_export_the_bag"
    ),
    "exo experiment benchmark-2dof --out runs/2dof": "test_experiments",
    "exo experiment benchmark-2dof --out DIR": "test_experiments",  # docs/benchmark-2dof.md
    "python -m exo_bringup.experiments.benchmark_2dof --out DIR [--control-period 1e-4] [--derivative difference] ...": (
        "test_experiments"
    ),
    "exo experiment table3 --trials 12 --out runs/table3": "test_experiments",
    "exo experiment tune --out runs/tune": "test_experiments",
    "python -m exo_bringup.experiments.reproduction": "test_reproduction_report",
    "ros2 run exo_bringup recorder --ros-args -p output_dir:=bag": "test_recorder_beside_the_loop_container",
    "ros2 run exo_bringup loop_container --ros-args -p exo_sim:mode:=realtime -p joint_controller:controller:=fsmc": (
        "test_recorder_beside_the_loop_container"
    ),
}
RUN_ELSEWHERE = {
    "make demo": "test/test_main_job.py::main_job",  # the same exo run, at time scale 0.1
    "make test": "the suite itself (.ci/run runs it on a fresh clone)",
    "exo run drinking --controller fsmc --gravity partial --seed 3 --out runs/fsmc-partial": (
        "test/test_main_job.py::main_job"
    ),
    "exo run drinking --gui": "test/test_run_gui.py::test_the_session_outlives_its_task_and_goes_on_from_the_page",
    "exo run drinking --namespace left_arm": "test/test_namespaces.py::test_each_stack_completes_its_task_under_its_namespace",
    "ros2 run exo_sim sim_node --ros-args -p mode:=realtime": (
        "test/test_start_order.py::test_any_start_order_reaches_an_accepted_goal"
    ),
    "ros2 run exo_control joint_controller --ros-args -p controller:=fsmc -p gravity:=partial": (
        "test/test_start_order.py::test_any_start_order_reaches_an_accepted_goal"
    ),
    "ros2 run exo_planning task_sequencer --ros-args -p use_sim_time:=true": (
        "test/test_start_order.py::test_any_start_order_reaches_an_accepted_goal"
    ),
    # src/exo_hw_bridge/README.md: the installed executable on a pseudo-terminal with the
    # emulated device at its far end (the port's name is the test's)
    "ros2 run exo_hw_bridge serial_bridge --ros-args -p port:=/dev/ttyACM0": "test/test_bridge_lifecycle.py::rig",
    # src/exo_hw_bridge/README.md: the installed controller with the real-time subscription
    "ros2 run exo_control joint_controller --ros-args -p state_reliability:=best_effort": (
        "test/test_controller_node_ros.py::test_the_state_subscription_takes_the_reliability_it_is_given"
    ),
    # src/exo_planning/README.md: the installed executable, the node and one shot
    "ros2 run exo_planning teach_pose": "test/test_teach_ros.py::teach",
    "ros2 run exo_planning teach_pose --task drinking --pose grasp": (
        "test/test_teach_ros.py::test_one_shot_cli_captures_one_state_and_exits"
    ),
    # docs/console.md: the console alone, on a port the system gives (port:=0)
    "operator_console --ros-args -p port:=8080": (
        "test/test_console_signals.py::test_console_exits_promptly_with_pages_connected"
    ),
}
NOT_RUNNABLE_HERE = {
    "sudo apt install ros-dev-tools python3-venv": ("no ROS apt repository here", "test/test_dependencies.py"),
    "sudo rosdep init": ("no rosdep here", "test/test_dependencies.py"),
    "rosdep update": ("no rosdep here", "test/test_dependencies.py"),
    "source /opt/ros/jazzy/setup.bash": ("no /opt/ros/jazzy here", "make setup (the wheels instead)"),
    "rosdep install --from-paths src --ignore-src -y --skip-keys python3-numba": (
        "no rosdep here; every key is checked against rosdistro",
        "test/test_dependencies.py",
    ),
    "python3 -m venv --system-site-packages .venv": ("no system ROS to see", "make setup (a plain venv)"),
    ".venv/bin/pip install -r requirements/base.txt -c requirements/constraints.txt": (
        "make setup installs the same files with the wheels",
        "make setup",
    ),
    ". tools/env.sh": ("run after make setup", "test_make_setup_then_env_is_a_no_op_that_puts_exo_on_the_path"),
    "source tools/env.sh": ("run after make setup", "test_make_setup_then_env_is_a_no_op_that_puts_exo_on_the_path"),
    "python -m colcon build --base-paths src": ("make setup runs this very command", "make setup"),
    'ros2 action send_goal /exo/execute_task exo_msgs/action/ExecuteTask "{task: drinking}" --feedback': (
        "no ros2cli wheel; the same goal is sent with rclpy's ActionClient",
        "test/test_start_order.py::test_any_start_order_reaches_an_accepted_goal",
    ),
    "ros2 launch exo_bringup exo.launch.py controller:=fsmc gravity:=partial": (
        "no launch wheel; the processes it starts are exo run's (exo_bringup.system)",
        "src/exo_bringup/test/test_system.py",
    ),
    "ros2 lifecycle set /serial_bridge configure": (
        "no ros2cli wheel; the same transition is requested through /serial_bridge/change_state",
        "test/test_bridge_lifecycle.py::test_configure_checks_the_device_and_applies_no_torque",
    ),
    "ros2 lifecycle set /serial_bridge activate": (
        "no ros2cli wheel; the same transition is requested through /serial_bridge/change_state",
        "test/test_bridge_lifecycle.py::test_activate_applies_the_commands",
    ),
    "ros2 bag info bag": (
        "no rosbag2 wheel; the metadata is decoded as its MCAP plugin decodes it, and rosbags opens the bag",
        "src/exo_bringup/test/test_recorder.py",
    ),
}


def _test_exists(reference: str) -> bool:
    """Whether 'path::name' names a function or fixture defined in that file (by its text)."""
    path, _, name = reference.partition("::")
    file = ROOT / path
    if not file.is_file():
        return False
    return not name or re.search(rf"^def {re.escape(name)}\(", file.read_text(), re.MULTILINE) is not None


def test_every_readme_command_is_run_by_a_test():
    shown = {doc.relative_to(ROOT): readme_commands(doc.read_text()) for doc in DOCS}
    assert "exo run drinking --hardware emulated" in shown[Path("README.md")]  # the parser reads the blocks
    assert "ros2 lifecycle set /serial_bridge activate" in shown[Path("src/exo_hw_bridge/README.md")]
    commands = [c for doc_commands in shown.values() for c in doc_commands]
    tables = (RUN_HERE, RUN_ELSEWHERE, NOT_RUNNABLE_HERE)
    unaccounted = [c for c in commands if not any(c in table for table in tables)]
    assert not unaccounted, f"documented commands no test runs (add each to a table here): {unaccounted}"
    stale = [c for table in tables for c in table if c not in commands]
    assert not stale, f"commands no document shows any more: {stale}"
    here = {name for name, value in globals().items() if name.startswith("test_") and callable(value)}
    assert set(RUN_HERE.values()) <= here, set(RUN_HERE.values()) - here
    elsewhere = [r for r in RUN_ELSEWHERE.values() if r.startswith(("test/", "src/"))]
    elsewhere += [r for _, r in NOT_RUNNABLE_HERE.values() if r.startswith(("test/", "src/"))]
    missing = [r for r in elsewhere if not _test_exists(r)]
    assert not missing, f"named tests that do not exist: {missing}"


def _exo(*args, cwd: Path, timeout: float = 300.0) -> subprocess.CompletedProcess:
    """The installed `exo` command, its output kept."""
    return subprocess.run(
        ["exo", *map(str, args)], capture_output=True, text=True, timeout=timeout, cwd=cwd, env=dict(os.environ)
    )


def _logs(out: Path) -> str:
    return "\n".join(f"--- {p.name}\n{p.read_text()[-3000:]}" for p in sorted((out / "logs").glob("*.log")))


def _assert_task_succeeded(proc: subprocess.CompletedProcess, out: Path) -> dict:
    """exo run exited 0 saying the task succeeded, and its report agrees."""
    assert proc.returncode == 0 and "task succeeded" in proc.stdout, (
        f"exit {proc.returncode}\n{proc.stdout}\n{proc.stderr}\n{_logs(out)}"
    )
    report = json.loads((out / "report.json").read_text())
    assert report["verdict"]["success"] is True and report["verdict"]["control_failures"] == [], report["verdict"]
    return report


def _message_counts(bag: Path) -> dict:
    """Messages per topic, as rosbags (an independent rosbag2 reader) counts them."""
    from rosbags.rosbag2 import Reader

    with Reader(bag) as reader:
        return {c.topic: c.msgcount for c in reader.connections}


def test_make_setup_then_env_is_a_no_op_that_puts_exo_on_the_path():
    """`make setup && . tools/env.sh` puts `exo` on the path, and a second `make setup` with
    nothing changed reinstalls nothing (the README's 0.06 s; 20 s bounds a make that only
    checks its files on a loaded machine, where a colcon build or a pip install takes
    minutes). Under `make test` the first is a no-op too: the suite's own set-up ran it."""
    command = ["bash", "-c", "make setup && . tools/env.sh && command -v exo"]
    first = subprocess.run(command, capture_output=True, text=True, timeout=1800, cwd=ROOT)
    assert first.returncode == 0, first.stdout + first.stderr
    assert first.stdout.strip().splitlines()[-1] == str(INSTALL / "exo_bringup/lib/exo_bringup/exo"), first.stdout
    started = time.monotonic()
    second = subprocess.run(["make", "setup"], capture_output=True, text=True, timeout=600, cwd=ROOT)
    took = time.monotonic() - started
    assert second.returncode == 0, second.stdout + second.stderr
    assert took < 20.0 and "colcon build" not in second.stdout and "pip install" not in second.stdout, (
        took,
        second.stdout,
    )


@pytest.fixture(scope="module")
def eating_run(tmp_path_factory):
    """`exo run eating --controller pd --gravity full`, at TIME_SCALE: (folder, report)."""
    out = tmp_path_factory.mktemp("readme") / "eating"
    proc = _exo(
        "run", "eating", "--controller", "pd", "--gravity", "full", "--time-scale", TIME_SCALE, "--out", out, cwd=ROOT
    )
    return out, _assert_task_succeeded(proc, out)


def test_eating_with_pd_and_full_gravity(eating_run):
    out, report = eating_run
    assert (report["task"], report["controller"], report["gravity"]) == ("eating", "pd", "full")
    counts = _message_counts(out / "bag")
    assert counts["/joint_states"] > 0 and counts["/exo/controller_state"] > 0, counts


def test_analyze_replay_recover_and_export_the_bag(eating_run, tmp_path):
    """exo analyze, exo replay --rate 2, exo bag recover and exo export --format mat on the
    eating run's bag."""
    import scipy.io

    run, report = eating_run
    bag = run / "bag"
    analyze = _exo("analyze", bag, "--out", tmp_path / "summary", cwd=tmp_path)
    assert analyze.returncode == 0, analyze.stdout + analyze.stderr
    summary = json.loads((tmp_path / "summary" / "report.json").read_text())
    assert json.dumps(summary).count('"eating"') >= 1, summary  # the one run, found and analysed

    # Replay at twice the speed: its length is half the bag's, plus start-up.
    replay = _exo("replay", bag, "--rate", 2, cwd=tmp_path)
    assert replay.returncode == 0, replay.stdout + replay.stderr

    recover = _exo("bag", "recover", bag, cwd=tmp_path)
    assert recover.returncode == 0 and "needs no recovery" in recover.stdout, recover.stdout + recover.stderr

    export = _exo("export", bag, "--format", "mat", "--out", tmp_path / "export", cwd=tmp_path)
    assert export.returncode == 0, export.stdout + export.stderr
    (mat,) = (tmp_path / "export").glob("*.mat")
    tables = scipy.io.loadmat(mat, squeeze_me=True, struct_as_record=False)
    counts = _message_counts(bag)
    joint_states = next(v for k, v in tables.items() if not k.startswith("__") and "joint_states" in k)
    assert len(joint_states.log_time_s) == counts["/joint_states"], (len(joint_states.log_time_s), counts)


def test_drinking_through_the_emulated_device(tmp_path):
    """`exo run drinking --hardware emulated` (real time, the serial path to an emulated Due)."""
    out = tmp_path / "run"
    proc = _exo("run", "drinking", "--hardware", "emulated", "--time-scale", TIME_SCALE, "--out", out, cwd=tmp_path)
    report = _assert_task_succeeded(proc, out)
    assert report["task"] == "drinking"


def test_drinking_on_a_serial_port(tmp_path):
    """`exo run drinking --hardware serial --port PORT --mode realtime`, PORT a pseudo-terminal
    with the emulated device (the firmware's logic) at its far end, as a Due on /dev/ttyACM0:
    the bridge opens the port, finds the device, enables the motors and the task starts; then
    Ctrl-C stops it (exit 130, no traceback). What this
    command adds to `--hardware emulated` is the user's port; a whole task on the real-time
    serial path is test_drinking_through_the_emulated_device's and test_emulated_drinking's."""
    link = tmp_path / "ttyACM0"
    device = Process(python_module("exo_hw_bridge.emulated_device", "--link", link), "device", tmp_path)
    out, log = tmp_path / "run", tmp_path / "exo_run.txt"
    try:
        assert poll_until(link.exists, 30.0), device.output()
        with log.open("w") as sink:
            proc = subprocess.Popen(
                ["exo", "run", "drinking", "--hardware", "serial", "--port", str(link), "--mode", "realtime"]
                + ["--out", str(out)],
                stdout=sink,
                stderr=subprocess.STDOUT,
                cwd=tmp_path,
                preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),  # as a terminal's job
            )
            # 90 s: start-up, configure, activate and the 2 s settle on a loaded machine
            started = lambda: "phase initial_hold" in log.read_text() or proc.poll() is not None  # noqa: E731
            poll_until(lambda: started() or None, 90.0, period=0.1)
            assert proc.poll() is None and "motors enabled" in log.read_text(), log.read_text()
            proc.send_signal(signal.SIGINT)
            code = proc.wait(timeout=60)
    finally:
        device.stop()
    text = log.read_text()
    assert code == 130 and "interrupted; stopping every process" in text, text
    bridge_log = (out / "logs" / "serial_bridge.log").read_text()
    for name, content in (("exo run", text), ("serial_bridge", bridge_log)):
        assert "Traceback" not in content, f"{name}:\n{content[-3000:]}"
    assert str(link) in bridge_log, bridge_log[-3000:]  # the bridge opened the port it was given


def test_recorder_beside_the_loop_container(ros_node, tmp_path):
    """The two executables as `ros2 run` runs them (install/PKG/lib/PKG/EXE), with the README's
    parameters: the composed simulator and controller run the loop in real time, the recorder
    writes `bag` in the current folder; both stop on Ctrl-C with exit 0, and the bag opens
    with the states and controller states the recorder said it wrote."""
    from diagnostic_msgs.msg import DiagnosticArray

    from rosutil import spin_until

    written = {}

    def on_diagnostics(msg):
        for status in msg.status:
            if status.name == "recorder":
                written.update({kv.key: kv.value for kv in status.values})

    ros_node.create_subscription(DiagnosticArray, "/diagnostics", on_diagnostics, 10)
    exe = lambda package, name: INSTALL / package / "lib" / package / name  # noqa: E731
    container = Process(
        [exe("exo_bringup", "loop_container"), "--ros-args", "-p", "exo_sim:mode:=realtime"]
        + ["-p", "joint_controller:controller:=fsmc"],
        "loop_container",
        tmp_path,
    )
    recorder = subprocess.Popen(
        [exe("exo_bringup", "recorder"), "--ros-args", "-p", "output_dir:=bag"],
        cwd=tmp_path,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )
    try:
        # One second of the loop recorded: 500 states at 500 Hz. 60 s: the start-up of both
        # processes (kernels from the cache) and discovery on a loaded machine.
        enough = lambda: int(written.get("written /exo/controller_state", 0)) >= 500  # noqa: E731
        assert spin_until(ros_node, enough, 60.0), f"{written}\n{container.output()}"
    finally:
        recorder.send_signal(signal.SIGINT)
        recorder_output = recorder.communicate(timeout=30)[0]
        container_code = container.stop()
    assert recorder.returncode == 0, recorder_output
    assert container_code == 0, container.output()
    counts = _message_counts(tmp_path / "bag")
    assert counts["/joint_states"] >= 500 and counts["/exo/controller_state"] >= 500, counts


def test_experiments(tmp_path):
    """exo experiment benchmark-2dof, table3 and tune, each a short variant; the 2-DOF
    benchmark also as its module, with the options docs/benchmark-2dof.md shows."""
    runs = [
        ("benchmark-2dof", ["--duration", 2.0, "--no-figures"], "results.json"),
        ("table3", ["--trials", 1, "--time-scale", 0.1, "--quiet"], "table3.json"),
        ("tune", ["--seeds", 1, "--time-scale", 0.2, "--joints", "elbow_flexion"], "tuning.json"),
    ]
    for name, options, result in runs:
        out = tmp_path / name
        proc = _exo("experiment", name, "--out", out, *options, cwd=tmp_path)
        assert proc.returncode == 0, f"{name}: {proc.stdout}\n{proc.stderr}"
        assert json.loads((out / result).read_text()), name
    out = tmp_path / "benchmark_2dof_module"
    # 1.5 s: the metrics start at 1 s, and T_s = 0.1 ms makes every simulated second costly
    module = ["--out", out, "--control-period", 1e-4, "--derivative", "difference", "--duration", 1.5, "--no-figures"]
    proc = subprocess.run(
        python_module("exo_bringup.experiments.benchmark_2dof", *map(str, module)),
        capture_output=True,
        text=True,
        timeout=300,
        cwd=tmp_path,
        env=dict(os.environ),
    )
    assert proc.returncode == 0, f"{proc.stdout}\n{proc.stderr}"
    assert json.loads((out / "results.json").read_text())["settings"], proc.stdout


def test_reproduction_report(tmp_path):
    """python -m exo_bringup.experiments.reproduction, short: one trial, a tenth of the task,
    no tuning and no sensitivity run, a 2 s benchmark, into a temporary report."""
    report = tmp_path / "REPRODUCTION.md"
    command = python_module(
        "exo_bringup.experiments.reproduction",
        *("--out", report, "--work", tmp_path / "work", "--trials", 1, "--time-scale", 0.1),
        *("--benchmark-duration", 2.0, "--skip-tuning", "--skip-sensitivity", "--quiet"),
    )
    proc = subprocess.run([str(a) for a in command], capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "Table III" in report.read_text()
