"""The laptop beside the wheelchair: the control stack on one host, the operator console and
a recorder on another, over a real network link, with SUBNET discovery and one domain.

The two hosts are two network namespaces joined by a veth pair (traffic stays inside them).
Host "chair" runs `exo run drinking` (simulator, controller, sequencer and its own recorder);
host "laptop" runs the operator console and a second recorder. Fast DDS is limited to UDPv4
on both (FASTDDS_BUILTIN_TRANSPORTS): processes on one kernel would otherwise meet through
shared memory and never use the link. The laptop's bag must hold the same control-loop
messages as the chair's, the console must show the task end, and the link must have carried
at least the bytes of what the laptop recorded.

Needs root (network namespaces); skipped with the reason elsewhere.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from rosutil import Process, child_env, poll_until

pytestmark = pytest.mark.ros

#: The drinking task in 6.8 s of sim time (as test_main_job).
TIME_SCALE = 0.1
#: A lockstep task with every node on a 2-core machine, its start included.
RUN_TIMEOUT_S = 600
CONSOLE_TIMEOUT_S = 60
#: Per-cycle topics both recorders must hold identically.
LOOP_TOPICS = ("/joint_states", "/exo/joint_commands", "/exo/controller_state")


def _ip(*args) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)


@pytest.fixture(scope="module")
def hosts():
    """Two namespaces "chair" (10.213.X.1) and "laptop" (10.213.X.2) joined by a veth pair."""
    tag = os.getpid() % 10000
    chair, laptop = f"exo_chair{tag}", f"exo_laptop{tag}"
    veth = (f"exo_c{tag}", f"exo_l{tag}")
    subnet = f"10.213.{tag % 250}"
    if os.geteuid() != 0:
        pytest.skip("network namespaces need root")
    made = _ip("netns", "add", chair)
    if made.returncode != 0:
        pytest.skip(f"network namespaces cannot be made here: {made.stderr.strip()}")
    try:
        steps = [
            ("netns", "add", laptop),
            ("link", "add", veth[0], "type", "veth", "peer", "name", veth[1]),
            ("link", "set", veth[0], "netns", chair),
            ("link", "set", veth[1], "netns", laptop),
        ]
        for ns, dev, host in ((chair, veth[0], 1), (laptop, veth[1], 2)):
            steps += [
                ("-n", ns, "addr", "add", f"{subnet}.{host}/24", "dev", dev),
                ("-n", ns, "link", "set", "lo", "up"),
                ("-n", ns, "link", "set", dev, "up"),
                # discovery is multicast (239.255.0.1): route it over the link
                ("-n", ns, "route", "add", "224.0.0.0/4", "dev", dev),
            ]
        for step in steps:
            done = _ip(*step)
            assert done.returncode == 0, f"ip {' '.join(step)}: {done.stderr}"
        yield {"chair": chair, "laptop": laptop, "laptop_dev": veth[1]}
    finally:
        _ip("netns", "del", chair)
        _ip("netns", "del", laptop)


def _in(ns: str, *cmd) -> list:
    return ["ip", "netns", "exec", ns, *[str(c) for c in cmd]]


#: What a second machine is configured with (README, "DDS on one machine, and talking to
#: another"), plus UDP only (see the module docstring), without the loopback profile a
#: caller may have chosen (README, same section).
NETWORK_ENV = {
    "ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET",
    "FASTDDS_BUILTIN_TRANSPORTS": "UDPv4",
    "FASTRTPS_DEFAULT_PROFILES_FILE": None,
}


def _rx_bytes(ns: str, dev: str) -> int:
    done = subprocess.run(_in(ns, "cat", f"/sys/class/net/{dev}/statistics/rx_bytes"), capture_output=True, text=True)
    return int(done.stdout)


def _console_state(ns: str, port: int) -> dict | None:
    probe = (
        "import urllib.request\n"
        f"print(urllib.request.urlopen('http://127.0.0.1:{port}/api/state', timeout=5).read().decode())\n"
    )
    done = subprocess.run(_in(ns, sys.executable, "-c", probe), capture_output=True, text=True, timeout=30)
    return json.loads(done.stdout) if done.returncode == 0 else None


@pytest.fixture(scope="module")
def two_host_run(hosts, tmp_path_factory):
    import re

    tmp = tmp_path_factory.mktemp("two_hosts")
    env = dict(NETWORK_ENV)
    laptop_bag = tmp / "laptop_bag"
    recorder = Process(
        _in(
            hosts["laptop"],
            "recorder",
            "--ros-args",
            "-r",
            "__node:=laptop_recorder",
            "-p",
            f"output_dir:={laptop_bag}",
            "-p",
            "discovery_period_s:=0.1",
        ),
        "laptop_recorder",
        tmp,
        env=env,
    )
    console = Process(
        _in(hosts["laptop"], "operator_console", "--ros-args", "-p", "port:=0"), "operator_console", tmp, env=env
    )
    chair_run = None
    try:
        url = poll_until(lambda: re.search(r"http://127\.0\.0\.1:(\d+)/", console.output()), CONSOLE_TIMEOUT_S)
        assert url, f"the console did not start:\n{console.output()}"
        port = int(url.group(1))
        rx_before = _rx_bytes(hosts["laptop"], hosts["laptop_dev"])
        out = tmp / "chair"
        chair_run = subprocess.run(
            _in(hosts["chair"], "exo", "run", "drinking", "--time-scale", TIME_SCALE, "--seed", 3, "--out", out),
            capture_output=True,
            text=True,
            timeout=RUN_TIMEOUT_S,
            env=child_env(env),
        )
        assert chair_run.returncode == 0, f"exo run on the chair failed:\n{chair_run.stdout}\n{chair_run.stderr}"
        # The console heard the sequencer's last status over the link.
        state = poll_until(
            lambda: (s := _console_state(hosts["laptop"], port)) and s["task"].get("state") == "succeeded" and s,
            CONSOLE_TIMEOUT_S,
            period=0.5,
        )
        rx_after = _rx_bytes(hosts["laptop"], hosts["laptop_dev"])
    finally:
        recorder_code = recorder.stop()
        console.stop()
    assert recorder_code == 0, recorder.log_path.read_text(errors="replace")
    return {
        "chair_bag": out / "bag",
        "laptop_bag": laptop_bag,
        "console_state": state,
        "console_log": console.log_path.read_text(errors="replace"),
        "rx_bytes": rx_after - rx_before,
    }


def test_the_laptop_records_what_the_chair_recorded(two_host_run):
    from exo_bringup.bag import read_raw

    for topic in LOOP_TOPICS:
        chair = [m.data for m in read_raw(two_host_run["chair_bag"], [topic])]
        laptop = [m.data for m in read_raw(two_host_run["laptop_bag"], [topic])]
        assert chair, topic
        assert laptop == chair, f"{topic}: the laptop has {len(laptop)} messages, the chair {len(chair)}"


def test_the_console_on_the_laptop_saw_the_task_succeed(two_host_run):
    state = two_host_run["console_state"]
    assert state, f"the console never showed the task's end:\n{two_host_run['console_log'][-3000:]}"
    assert state["task"]["task"] == "drinking"
    assert state["plot_samples"] > 0, "no controller state reached the console"


def test_the_data_crossed_the_link(two_host_run):
    from exo_bringup.bag import bag_summary

    recorded = sum(f.stat().st_size for f in two_host_run["laptop_bag"].glob("*.mcap"))
    summary = bag_summary(two_host_run["laptop_bag"])
    assert summary["/joint_states"]["count"] > 0
    # The bag is LZ4-compressed, so the link carried at least its size (and in fact far more).
    assert two_host_run["rx_bytes"] > recorded, (two_host_run["rx_bytes"], recorded)
