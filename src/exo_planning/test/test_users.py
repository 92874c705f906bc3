"""User profiles (config/users): the Table IV subject and a taller user."""

import numpy as np

from exo_planning.kinematics import hand_position
from exo_planning.robot_model import load_robot_model


def test_default_profile_is_the_table_iv_subject():
    base, default = load_robot_model(), load_robot_model(user="default")
    assert default.user == "default"
    assert default.link_lengths == base.link_lengths == (0.33, 0.37)
    assert (default.human_upper_arm.mass_kg, default.human_forearm.mass_kg) == (1.386, 0.886)
    assert default.human_upper_arm == base.human_upper_arm and default.human_forearm == base.human_forearm


def test_tall_profile_changes_link_lengths_and_masses_only():
    base, tall = load_robot_model(), load_robot_model(user="example_tall")
    assert tall.user == "example_tall"
    assert tall.link_lengths == (0.36, 0.40)
    assert (tall.human_upper_arm.mass_kg, tall.human_forearm.mass_kg) == (1.8, 1.1)
    assert tall.exo_upper_arm == base.exo_upper_arm
    np.testing.assert_array_equal(tall.position_limits_rad, base.position_limits_rad)
    # the longer arm reaches further: arm hanging, hand 0.76 m below the shoulder
    np.testing.assert_allclose(hand_position([0.0, -np.pi / 2, 0.0], tall.link_lengths), [0, -0.76, 0], atol=1e-15)
