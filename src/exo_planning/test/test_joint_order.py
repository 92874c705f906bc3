"""robot_model.joint_order: the one reordering of values given per joint name."""

import itertools

import pytest

from exo_planning.robot_model import ACTUATED_JOINTS, JOINT_NAMES, JointOrderError, joint_order


@pytest.mark.parametrize("names", list(itertools.permutations(ACTUATED_JOINTS)))
def test_every_permutation_reorders_to_the_actuated_joints(names):
    values = [f"value of {n}" for n in names]
    for exact in (False, True):
        order = joint_order(names, exact=exact)
        assert [values[i] for i in order] == [f"value of {j}" for j in ACTUATED_JOINTS]


def test_a_larger_robot_state_is_read_unless_exact():
    # The four DH joints hold the passive shoulder rotation beside the three actuated ones.
    assert joint_order(JOINT_NAMES) == [0, 2, 3]
    with pytest.raises(JointOrderError, match=r"are not \['shoulder_abduction'"):
        joint_order(JOINT_NAMES, exact=True)


@pytest.mark.parametrize(
    "names, exact, message",
    [
        (["shoulder_abduction", "shoulder_flexion"], False, r"lack \['elbow_flexion'\]"),
        (["shoulder_abduction", "shoulder_flexion"], True, "are not"),
        # A repeated name in place of a missing one: the count is right, the set is not.
        (["shoulder_abduction", "shoulder_flexion", "shoulder_flexion"], True, "are not"),
        ([], False, "lack"),
    ],
)
def test_missing_or_repeated_names_are_refused_with_the_reason(names, exact, message):
    with pytest.raises(JointOrderError, match=message):
        joint_order(names, exact=exact)


def test_any_list_of_joints_can_be_asked_for():
    assert joint_order(["a", "b", "c"], ["c", "a"]) == [2, 0]
    assert joint_order(["b", "a"], ["a", "b"], exact=True) == [1, 0]


def test_values_in_joint_order_reorders_and_names_a_wrong_count():
    from exo_planning.robot_model import JointCountError, values_in_joint_order

    names = ["elbow_flexion", "shoulder_abduction", "shoulder_flexion"]
    assert values_in_joint_order(names, [3, 1, 2]).tolist() == [1.0, 2.0, 3.0]
    with pytest.raises(JointCountError, match="2 efforts for 3 joints"):
        values_in_joint_order(names, [1.0, 2.0], quantity="efforts")
    # Wrong names are found before the count, and are not a count error.
    with pytest.raises(JointOrderError, match="are not") as refused:
        values_in_joint_order(names[:2], [1.0])
    assert not isinstance(refused.value, JointCountError)
