"""Two whole stacks in one ROS domain at once, each under its own namespace (`exo run
--namespace`): both complete their task, and no message crosses from one to the other.

Each stack is every node its own process over real DDS, in lockstep with its own simulator:
the left arm does the drinking task, the right arm the eating task, with different seeds.
A crossing would show in the bags: a topic outside the stack's namespace, a task status of
the other task, a command answering a state the stack's own plant never sent, or a clock
that steps backwards (two simulators' ticks interleaved).
"""

from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest

pytestmark = pytest.mark.ros

#: (namespace, task, time scale, seed): the shortest time scales the trajectory admission
#: limits take for each task (eating at 0.1 exceeds shoulder_abduction's 1.6 rad/s).
STACKS = (("left", "drinking", 0.1, 3), ("right", "eating", 0.15, 4))
#: A lockstep task in 7-9 s of sim time; two stacks share the two cores.
RUN_TIMEOUT_S = 600


@pytest.fixture(scope="module")
def two_stacks(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("namespaces")
    procs = {}
    for namespace, task, scale, seed in STACKS:
        cmd = ["exo", "run", task, "--namespace", namespace, "--time-scale", str(scale), "--seed", str(seed)]
        cmd += ["--out", str(tmp / namespace)]
        procs[namespace] = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    outputs = {}
    try:
        for namespace, proc in procs.items():
            outputs[namespace] = proc.communicate(timeout=RUN_TIMEOUT_S)[0]
    finally:
        for proc in procs.values():
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    for namespace, proc in procs.items():
        logs = "\n".join(
            f"--- {p.name}\n{p.read_text(errors='replace')[-2000:]}"
            for p in sorted((tmp / namespace / "logs").glob("*.log"))
        )
        assert proc.returncode == 0, f"{namespace}: exo run exited {proc.returncode}:\n{outputs[namespace]}\n{logs}"
    return tmp, outputs


@pytest.mark.parametrize("namespace, task", [(s[0], s[1]) for s in STACKS])
def test_each_stack_completes_its_task_under_its_namespace(two_stacks, namespace, task):
    from exo_bringup.bag import bag_summary

    tmp, outputs = two_stacks
    assert f"namespace: /{namespace}" in outputs[namespace]
    assert "task succeeded" in outputs[namespace]
    report = json.loads((tmp / namespace / "report.json").read_text())
    assert report["task"] == task and report["verdict"]["success"] is True
    topics = set(bag_summary(tmp / namespace / "bag"))
    # /rosout is the graph's one log (shared by design); every other topic is the stack's own.
    foreign = sorted(t for t in topics - {"/rosout"} if not t.startswith(f"/{namespace}/"))
    assert foreign == [], f"{namespace}'s bag holds topics of no namespace or another one"
    for name in ("joint_states", "clock", "exo/joint_commands", "exo/controller_state", "exo/task/status"):
        assert f"/{namespace}/{name}" in topics, name


@pytest.mark.parametrize("namespace, task", [(s[0], s[1]) for s in STACKS])
def test_no_message_crosses_between_the_stacks(two_stacks, namespace, task):
    from exo_bringup.bag import read_messages, stamp_s
    from exo_planning.stamps import stamp_to_seconds

    tmp, _ = two_stacks
    ns = f"/{namespace}"
    by_topic = {}
    wanted = [f"{ns}/joint_states", f"{ns}/exo/joint_commands", f"{ns}/clock", f"{ns}/exo/task/status"]
    for message in read_messages(tmp / namespace / "bag", wanted):
        by_topic.setdefault(message.topic, []).append(message.msg)
    # Only this stack's task was ever reported on its status topic (idle statuses name none).
    assert {m.task for m in by_topic[f"{ns}/exo/task/status"]} - {""} == {task}
    # One simulator's clock: sim time never goes back, and once stepping (after the start
    # service; before it the paused simulator repeats time 0) moves at every tick.
    clock = np.array([stamp_to_seconds(m.clock) for m in by_topic[f"{ns}/clock"]])
    assert np.all(np.diff(clock) >= 0.0), "the clock stepped backwards: two simulators' ticks are interleaved"
    assert np.all(np.diff(clock[clock > 0.0]) > 0.0), "a tick repeated: two simulators' ticks are interleaved"
    # Every command answers a state of this stack's own plant (its stamp is that state's).
    states = {stamp_s(m.header) for m in by_topic[f"{ns}/joint_states"]}
    commands = [stamp_s(m.header) for m in by_topic[f"{ns}/exo/joint_commands"]]
    assert commands and all(t in states for t in commands), "a command answers a state this plant never sent"
    # The lockstep simulator repeats its first state until a command answers it, and a
    # controller whose reader matched late answers the repeat too (sim_node,
    # FIRST_STATE_REPEAT_S): the first stamp may be answered more than once, no other.
    later = np.array(commands)[np.array(commands) != commands[0]]
    assert np.all(np.diff(later) > 0.0) and np.all(later > commands[0]), "commands of two controllers are interleaved"
