"""Teach mode: capture a pose into a task file, keep the rest of the file, refuse bad poses."""

import numpy as np
import pytest
import yaml

from exo_planning.kinematics import hand_position
from exo_planning.robot_model import load_robot_model
from exo_planning.tasks import load_task, task_path
from exo_planning.teach import TeachError, capture_pose

MODEL = load_robot_model()


@pytest.fixture
def task_file(tmp_path):
    path = tmp_path / "drinking.yaml"
    path.write_text(task_path("drinking").read_text())
    return path


def test_new_pose_is_appended_and_every_other_line_kept(task_file):
    before = task_file.read_text().splitlines()
    task = capture_pose(task_file, "cup_high", [0.2, -0.9, 1.9], MODEL, note="test")
    after = task_file.read_text().splitlines()
    assert len(after) == len(before) + 2
    inserted = [line for line in after if line not in before]
    assert inserted == ["  cup_high:", "    joints_rad: [0.200000, -0.900000, 1.900000]  # test"]
    assert [line for line in after if line not in inserted] == before  # order and comments intact
    np.testing.assert_array_equal(task.poses["cup_high"], [0.2, -0.9, 1.9])
    np.testing.assert_array_equal(load_task(task_file, MODEL).poses["cup_high"], [0.2, -0.9, 1.9])


def test_existing_pose_is_replaced_in_place(task_file):
    original = load_task(task_file, MODEL)
    text = task_file.read_text()
    capture_pose(task_file, "grasp", [0.3, -1.3, 1.6], MODEL, note="")
    new_text = task_file.read_text()
    reloaded = load_task(task_file, MODEL)
    np.testing.assert_array_equal(reloaded.poses["grasp"], [0.3, -1.3, 1.6])
    for name in ("initial", "mouth", "release"):
        np.testing.assert_array_equal(reloaded.poses[name], original.poses[name])
    data = yaml.safe_load(new_text)
    assert data["poses"]["grasp"] == {"joints_rad": [0.3, -1.3, 1.6], "description": "bottle on the table"}
    assert list(data["poses"]) == ["initial", "grasp", "mouth", "release"]
    # Lines outside the grasp entry are unchanged (the header and the steps).
    head = text.split("  grasp:")[0]
    tail = text.split("  mouth:")[1]
    assert new_text.startswith(head) and new_text.endswith(tail)
    assert reloaded.phase_names == original.phase_names


def test_position_capture_stores_fk_point(task_file):
    q = np.array([0.25, -1.25, 1.55])
    task = capture_pose(task_file, "grasp", q, MODEL, space="position", description="taught grasp")
    stored = yaml.safe_load(task_file.read_text())["poses"]["grasp"]
    np.testing.assert_allclose(stored["position_m"], hand_position(q, MODEL.link_lengths), atol=1e-5)
    assert stored["description"] == "taught grasp"
    np.testing.assert_allclose(task.poses["grasp"], q, atol=1e-4)


@pytest.mark.parametrize(
    "name, angles, match",
    [
        ("mouth", [0.1, -1.0, 2.6], "elbow_flexion = 2.6000 rad is outside"),
        ("mouth", [1.6, -1.0, 1.0], "shoulder_abduction"),
        ("mouth", [0.0, np.nan, 1.0], "finite"),
        ("mouth", [0.0, 1.0], "3 finite numbers"),
        ("bad name", [0.0, -1.0, 1.0], "identifier"),
    ],
)
def test_invalid_capture_leaves_file_unchanged(task_file, name, angles, match):
    before = task_file.read_bytes()
    with pytest.raises(TeachError, match=match):
        capture_pose(task_file, name, angles, MODEL)
    assert task_file.read_bytes() == before


def test_capture_that_makes_a_move_too_fast_is_refused(tmp_path):
    path = tmp_path / "quick.yaml"
    path.write_text(
        "initial_pose: a\nposes:\n  a:\n    joints_rad: [0.0, -1.2, 1.4]\n  b:\n    joints_rad: [0.1, -1.2, 1.4]\n"
        "steps:\n  - {phase: go, kind: move, to: b, duration_s: 1.0}\n"
    )
    before = path.read_bytes()
    with pytest.raises(
        TeachError, match=r"invalid, file unchanged: .*quick.yaml:8: .*peak speed of shoulder_abduction"
    ):
        capture_pose(path, "b", [1.4, -1.2, 1.4], MODEL)
    assert path.read_bytes() == before
    capture_pose(path, "b", [0.5, -1.2, 1.4], MODEL)  # 0.94 rad/s peak: accepted
    assert load_task(path, MODEL).poses["b"][0] == 0.5
