"""Tests of exo_bringup.system: which processes `exo run` starts, with which parameters."""

import pytest

from exo_bringup.system import (
    DEFAULT_TOPICS,
    OptionsError,
    SystemOptions,
    namespace_remaps,
    normalize_namespace,
    ros_args,
    system_nodes,
)


def by_name(specs) -> dict:
    return {s.name: s for s in specs}


def test_simulation_runs_everyone_on_sim_time_but_the_clock_and_the_controller():
    specs = by_name(system_nodes(SystemOptions(bag_dir="/tmp/x/bag", control_period_s=0.004)))
    assert list(specs) == ["recorder", "exo_sim", "joint_controller", "task_sequencer"]
    assert specs["recorder"].parameters["use_sim_time"] is True
    assert specs["task_sequencer"].parameters["use_sim_time"] is True
    # The simulator is the clock; the controller runs on the /joint_states stamps.
    assert specs["exo_sim"].parameters["use_sim_time"] is False
    assert specs["joint_controller"].parameters["use_sim_time"] is False
    assert specs["exo_sim"].parameters["control_period_s"] == 0.004
    assert specs["joint_controller"].parameters["control_period_s"] == 0.004
    assert specs["recorder"].parameters["topics"] == list(DEFAULT_TOPICS)


def test_emulated_device_gets_the_task_period_seed_and_link_the_bridge_opens():
    options = SystemOptions(
        hardware="emulated", mode="realtime", task="eating", seed=7, user="small", bag_dir="/tmp/run/bag"
    )
    specs = by_name(system_nodes(options))
    device, bridge = specs["emulated_device"], specs["serial_bridge"]
    assert not device.is_node
    args = list(device.arguments)
    value = {flag: args[args.index(flag) + 1] for flag in ("--link", "--seed", "--task", "--control-period", "--user")}
    assert value == {
        "--link": "/tmp/run/emulated_device.pty",
        "--seed": "7",
        "--task": "eating",
        "--control-period": "0.002",
        "--user": "small",
    }
    assert bridge.parameters["port"] == value["--link"]
    assert ros_args(device) == args  # not a node: no --ros-args
    assert all(s.parameters.get("use_sim_time", False) is False for s in specs.values())


@pytest.mark.parametrize(
    ("hardware", "mode", "reliability"),
    [("sim", "lockstep", "reliable"), ("sim", "realtime", "best_effort"), ("emulated", "realtime", "best_effort")],
)
def test_the_controller_takes_states_reliably_only_in_lockstep(hardware, mode, reliability):
    """In lockstep the plant waits for the answer to every state; in real time a lost state is
    skipped (exo_planning.qos.newest_state_qos)."""
    specs = by_name(system_nodes(SystemOptions(hardware=hardware, mode=mode, bag_dir="/tmp/x/bag")))
    assert specs["joint_controller"].parameters["state_reliability"] == reliability


def test_ros_args_quote_strings_and_spell_booleans_and_lists():
    spec = by_name(system_nodes(SystemOptions(gravity="none", bag_dir="/tmp/b")))["joint_controller"]
    args = ros_args(spec)
    assert args[:3] == ["--ros-args", "-r", "__node:=joint_controller"]
    assert "gravity:='none'" in args and "use_sim_time:=false" in args
    recorder = ros_args(by_name(system_nodes(SystemOptions(bag_dir="/tmp/b")))["recorder"])
    topics = [a for a in recorder if a.startswith("topics:=")]
    assert topics == ["topics:=[" + ",".join(f"'{t}'" for t in DEFAULT_TOPICS) + "]"]


@pytest.mark.parametrize(
    "options, message",
    [
        (SystemOptions(controller="lqr"), "--controller 'lqr'"),
        (SystemOptions(hardware="serial"), "needs --port"),
        (SystemOptions(hardware="emulated", mode="lockstep"), "lockstep needs --hardware sim"),
        (SystemOptions(control_period_s=0.0), "control period must be positive"),
    ],
)
def test_bad_options_are_refused_with_the_reason(options, message):
    with pytest.raises(OptionsError, match=message):
        system_nodes(options)


def test_exo_run_enables_the_motors_itself_and_marks_the_control_loop():
    options = SystemOptions(hardware="emulated", mode="realtime", bag_dir="/tmp/run/bag", enable_after_startup=True)
    specs = by_name(system_nodes(options))
    assert "autostart" not in specs["serial_bridge"].parameters  # exo run drives its life cycle
    loop = {name for name, spec in specs.items() if spec.control_loop}
    assert loop == {"emulated_device", "serial_bridge", "joint_controller"}
    # launch files (the default options) have no lifecycle manager: the bridge autostarts
    default = by_name(system_nodes(SystemOptions(hardware="emulated", mode="realtime", bag_dir="/tmp/run/bag")))
    assert default["serial_bridge"].parameters["autostart"] is True
    assert not any(spec.control_loop for spec in by_name(system_nodes(SystemOptions(bag_dir="/tmp/b"))).values())


def test_a_namespace_moves_every_node_and_its_clock_under_it():
    specs = by_name(system_nodes(SystemOptions(bag_dir="/tmp/b", namespace="left_arm")))
    for spec in specs.values():
        args = ros_args(spec)
        assert args[:7] == [
            "--ros-args",
            "-r",
            f"__node:={spec.name}",
            "-r",
            "__ns:=/left_arm",
            "-r",
            "/clock:=/left_arm/clock",
        ], spec.name
    # the root namespace adds nothing: names resolve as they always did
    assert namespace_remaps("") == namespace_remaps("/") == []
    assert ros_args(by_name(system_nodes(SystemOptions(bag_dir="/tmp/b")))["exo_sim"])[3] == "-p"
    # every default topic is relative but the two global ones
    assert {t for t in DEFAULT_TOPICS if t.startswith("/")} == {"/clock", "/rosout"}


@pytest.mark.parametrize("name, absolute", [("left", "/left"), ("/rig2/left", "/rig2/left"), ("_a1", "/_a1")])
def test_namespaces_are_made_absolute(name, absolute):
    assert normalize_namespace(name) == absolute


@pytest.mark.parametrize("name", ["2x", "left/", "a//b", "a-b", "a b", "left.arm"])
def test_names_rcl_refuses_are_refused(name):
    with pytest.raises(OptionsError, match="a ROS namespace is names of letters"):
        system_nodes(SystemOptions(namespace=name))
