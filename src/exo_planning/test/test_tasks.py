"""ADL task files: the Fig. 6 drinking timeline, poses, trajectories and load-time validation."""

import re

import numpy as np
import pytest
import yaml

from exo_planning.kinematics import hand_position
from exo_planning.robot_model import load_robot_model
from exo_planning.tasks import TaskError, list_tasks, load_task, parse_task, task_path

MODEL = load_robot_model()
FIG6 = [
    ("initial_hold", "hold", 0, 8),
    ("reach_grasp", "move", 8, 13),
    ("grasp", "glove", 13, 18),
    ("to_mouth", "move", 18, 28),
    ("drinking", "hold", 28, 43),
    ("to_release", "move", 43, 53),
    ("release", "glove", 53, 58),
    ("return", "move", 58, 68),
]


@pytest.fixture(scope="module")
def drinking():
    return load_task("drinking", MODEL)


def test_shipped_tasks_listed():
    assert {"drinking", "eating"} <= set(list_tasks())


def test_drinking_timeline_is_fig6(drinking):
    got = [(p.name, p.kind, p.start_s, p.end_s) for p in drinking.phases]
    assert got == FIG6
    assert drinking.duration_s == 68.0
    assert [(e.time_s, e.command) for e in drinking.glove_events] == [(13.0, "close"), (53.0, "open")]
    assert [drinking.phase_at(t).name for t in (-1.0, 0.0, 7.99, 8.0, 30.0, 57.0, 68.0, 99.0)] == [
        "initial_hold",
        "initial_hold",
        "initial_hold",
        "reach_grasp",
        "drinking",
        "release",
        "return",
        "return",
    ]
    assert [drinking.glove_state_at(t) for t in (12.9, 13.0, 40.0, 53.0)] == ["open", "close", "close", "open"]
    assert drinking.progress(34.0) == 0.5


def test_operational_space_poses_solve_to_the_file_positions(drinking):
    raw = yaml.safe_load(task_path("drinking").read_text())["poses"]
    for name in ("grasp", "mouth", "release"):
        np.testing.assert_allclose(
            hand_position(drinking.poses[name], MODEL.link_lengths), raw[name]["position_m"], atol=1e-12
        )
        np.testing.assert_allclose(drinking.hand_positions[name], raw[name]["position_m"], atol=1e-12)
    np.testing.assert_array_equal(drinking.initial_pose, raw["initial"]["joints_rad"])


def test_poses_are_anatomically_plausible(drinking):
    pos = drinking.hand_positions
    # x0 lateral right, y0 up, z0 backward: forward is -z.
    for name in ("grasp", "release"):
        assert pos[name][1] < -0.1 and pos[name][2] < -0.3  # on the table: below and in front
    assert pos["mouth"][0] < 0 and pos["mouth"][1] > 0 and pos["mouth"][2] < -0.1  # medial, up, in front
    assert pos["mouth"][1] - pos["grasp"][1] > 0.2
    margin = MODEL.soft_margin_rad
    for q in drinking.poses.values():
        assert np.all(q >= MODEL.position_limits_rad[:, 0] + margin) and np.all(
            q <= MODEL.position_limits_rad[:, 1] - margin
        )


@pytest.mark.parametrize("name", ["drinking", "eating"])
def test_whole_task_trajectory_is_moderate_and_hits_every_pose(name):
    task = load_task(name, MODEL)
    traj = task.trajectory()
    assert traj.end_time == task.duration_s
    t = np.linspace(0.0, task.duration_s, 6801)
    q, dq, _ = traj.sample(t)
    peak = np.abs(dq).max(axis=0)
    assert np.all(peak < 1.0)
    np.testing.assert_allclose(peak, task.peak_joint_speed_rad_s, rtol=1e-3)
    assert np.all(q >= MODEL.position_limits_rad[:, 0]) and np.all(q <= MODEL.position_limits_rad[:, 1])
    for phase in task.phases:
        np.testing.assert_allclose(traj.sample(phase.end_s)[0], phase.target_joints, atol=1e-12)
        if phase.kind != "move":  # holds and glove actions keep the arm still
            inside = (t > phase.start_s) & (t < phase.end_s)
            np.testing.assert_allclose(q[inside], np.broadcast_to(phase.target_joints, q[inside].shape), atol=1e-12)


def test_segments_match_the_whole_trajectory(drinking):
    segments = list(drinking.segments())
    assert [p.name for p, _ in segments] == ["reach_grasp", "to_mouth", "to_release", "return"]
    whole = drinking.trajectory()
    for phase, spline in segments:
        assert (spline.start_time, spline.end_time) == (phase.start_s, phase.end_s)
        t = np.linspace(phase.start_s, phase.end_s, 50)
        for a, b in zip(spline.sample(t), whole.sample(t), strict=True):
            np.testing.assert_allclose(a, b, atol=1e-12)
    assert len(list(drinking.segments(include_holds=True))) == 8
    shifted = [s for _, s in drinking.segments(start_time_s=100.0)]
    assert shifted[0].start_time == 108.0


def test_time_scale_shortens_every_duration():
    short = load_task("drinking", MODEL, time_scale=0.1)
    assert short.duration_s == pytest.approx(6.8)
    assert [p.end_s for p in short.phases] == pytest.approx([0.1 * end for *_, end in FIG6])
    assert [e.time_s for e in short.glove_events] == pytest.approx([1.3, 5.3])
    np.testing.assert_allclose(short.peak_joint_speed_rad_s, 10 * load_task("drinking", MODEL).peak_joint_speed_rad_s)
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(TaskError, match="time_scale"):
            load_task("drinking", MODEL, time_scale=bad)


def test_taller_user_reaches_the_same_points_with_other_angles():
    tall = load_robot_model(user="example_tall")
    default_task, tall_task = load_task("drinking", MODEL), load_task("drinking", tall)
    np.testing.assert_allclose(tall_task.hand_positions["mouth"], default_task.hand_positions["mouth"], atol=1e-12)
    assert not np.allclose(tall_task.poses["mouth"], default_task.poses["mouth"])
    np.testing.assert_array_equal(tall_task.poses["initial"], default_task.poses["initial"])
    load_task("eating", tall)


def test_unknown_task_lists_the_available_ones():
    with pytest.raises(TaskError, match="available tasks: .*drinking.*eating"):
        load_task("juggling", MODEL)
    with pytest.raises(TaskError, match="not found"):
        load_task("/nonexistent/task.yaml", MODEL)


GOOD = """\
name: tiny
initial_pose: start
poses:
  start:
    joints_rad: [0.0, -1.2, 1.4]
  cup:
    position_m: [0.05, -0.20, -0.45]
steps:
  - {phase: wait, kind: hold, duration_s: 1.0}
  - {phase: reach, kind: move, to: cup, duration_s: 5.0}
  - {phase: close, kind: glove, command: close, duration_s: 1.0}
"""


def test_minimal_task_parses():
    task = parse_task(GOOD, MODEL, source="tiny.yaml")
    assert task.phase_names == ("wait", "reach", "close") and task.duration_s == 7.0


@pytest.mark.parametrize(
    "old, new, line, reason",
    [
        (
            "  - {phase: wait, kind: hold, duration_s: 1.0}",
            "  - {phase: wait, kind: hold, duration_s: 1.0, speed: 2}",
            9,
            "unknown key 'speed'",
        ),
        ("to: cup,", "to: mug,", 10, "unknown pose 'mug'"),
        ("[0.05, -0.20, -0.45]", "[0.0, 0.0, -0.9]", 7, "unreachable.*annulus"),
        ("[0.05, -0.20, -0.45]", "[0.0, 0.0, 0.5]", 7, "unreachable.*shoulder_flexion"),
        ("[0.0, -1.2, 1.4]", "[0.0, -1.2, 2.6]", 5, "elbow_flexion = 2.6000 rad is outside"),
        ("[0.0, -1.2, 1.4]", "[0.0, -1.2]", 5, "list of 3 numbers"),
        ("[0.0, -1.2, 1.4]", "[0.0, -1.2, .nan]", 5, "finite"),
        ("duration_s: 5.0}", "duration_s: -5.0}", 10, "must be positive"),
        (
            "duration_s: 5.0}",
            "duration_s: 0.1}",
            10,
            "peak speed of shoulder_abduction is 4.593 rad/s.*above its velocity limit",
        ),
        ("command: close", "command: shut", 11, "glove command must be one of"),
        ("command: close", "command: open", 11, "already open"),
        ("kind: hold", "kind: wait", 9, "kind must be one of"),
        ("  cup:\n", "  start:\n", 6, "duplicate key 'start'"),
        (
            "    position_m: [0.05, -0.20, -0.45]",
            "    position_m: [0.05, -0.20, -0.45]\n    joints_rad: [0, 0, 1]",
            6,
            "exactly one",
        ),
        ("initial_pose: start", "initial_pose: sofa", 2, "unknown pose 'sofa'"),
        (
            "  - {phase: wait, kind: hold, duration_s: 1.0}",
            "  - {phase: wait, kind: hold, duration_s: 1.0\n",
            11,
            "invalid YAML",
        ),
        ("name: tiny", "name: tiny\ncolour: red", 2, "unknown key 'colour'"),
        ("  - {phase: reach, kind: move, to: cup,", "  - {phase: wait, kind: move, to: cup,", 10, "already used"),
        (
            "  - {phase: reach, kind: move, to: cup, duration_s: 5.0}",
            "  - {phase: reach, kind: move, duration_s: 5.0}",
            10,
            "needs 'to",
        ),
    ],
)
def test_malformed_task_names_file_line_and_reason(tmp_path, old, new, line, reason):
    assert old in GOOD
    path = tmp_path / "broken.yaml"
    path.write_text(GOOD.replace(old, new))
    with pytest.raises(TaskError) as info:
        load_task(path, MODEL)
    assert info.value.line == line, str(info.value)
    assert str(info.value).startswith(f"{path}:{line}: ")
    assert re.search(reason, info.value.reason), str(info.value)


@pytest.mark.parametrize(
    "text, line, match",
    [
        ("", 1, "empty task file"),
        ("- 1\n- 2\n", 1, "expected a mapping"),
        (GOOD.split("steps:")[0] + "steps: []\n", 8, "non-empty list of steps"),
        (GOOD.replace("initial_pose: start\n", ""), 1, r"missing key\(s\) \['initial_pose'\]"),
    ],
)
def test_empty_and_incomplete_files_rejected(tmp_path, text, line, match):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(TaskError, match=match) as info:
        load_task(path, MODEL)
    assert info.value.line == line
