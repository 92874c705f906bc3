# Drinking task of Fig. 6 (Teng, Gull and Bai 2020, section V.B): reach a bottle on the
# table, grasp it with the glove, bring it to the mouth, hold while the user drinks, put
# it back and return. Format: exo_planning/README.md ("Task files").
#
# Frame 0 (robot.yaml): origin at the right shoulder, x0 lateral (to the user's right),
# y0 up, z0 backward, so "forward" is -z0. Positions are the hand's grasp point, m.
# The paper taught its poses by demonstration and does not print them; these are chosen
# for a seated user of Table IV (L_u = 0.33 m, L_f = 0.37 m), with the table top about
# 0.3 m below the shoulder. Operational-space poses are solved by IK for the loaded user,
# so a taller or shorter user reaches the same points in space.
name: drinking
description: >
  Fig. 6 drinking task: 0-8 s hold the initial pose, 8-13 s move to the grasp pose,
  13-18 s close the glove, 18-28 s move to the mouth, 28-43 s hold (drinking), 43-53 s
  move to the release pose, 53-58 s open the glove, 58-68 s return to the initial pose.
initial_pose: initial
glove_initial: open
poses:
  initial:
    # Forearm resting on the wheelchair armrest: abduction 0, upper arm flexed 21 deg
    # from hanging (theta3 = -68.8 deg), elbow flexed 80.2 deg; hand 0.23 m below and
    # 0.48 m in front of the shoulder.
    joints_rad: [0.0, -1.2, 1.4]
    description: forearm on the armrest
  grasp:
    # Bottle on the table in front, slightly lateral: 5 cm right, 20 cm below, 45 cm in
    # front of the shoulder (IK: abduction 14.0 deg, theta3 -73.0 deg, elbow 90.2 deg).
    position_m: [0.05, -0.20, -0.45]
    description: bottle on the table
  mouth:
    # Bottle at the mouth: 12 cm medial, 8 cm above and 25 cm in front of the shoulder
    # (IK: abduction 56.3 deg, theta3 -43.1 deg, elbow 131.7 deg; with joint 2 fixed the
    # hand reaches medially by raising the elbow sideways, as in drinking from a bottle).
    position_m: [-0.12, 0.08, -0.25]
    description: bottle at the mouth
  release:
    # Put the bottle down 5 cm to the right of where it was taken (IK: abduction
    # 26.6 deg, theta3 -82.2 deg, elbow 98.4 deg).
    position_m: [0.10, -0.20, -0.40]
    description: bottle back on the table
steps:
  - {phase: initial_hold, kind: hold, duration_s: 8.0}
  - {phase: reach_grasp, kind: move, to: grasp, duration_s: 5.0}
  - {phase: grasp, kind: glove, command: close, duration_s: 5.0}
  - {phase: to_mouth, kind: move, to: mouth, duration_s: 10.0}
  - {phase: drinking, kind: hold, duration_s: 15.0}
  - {phase: to_release, kind: move, to: release, duration_s: 10.0}
  - {phase: release, kind: glove, command: open, duration_s: 5.0}
  # Fig. 6 ends with "back to the initial position" without a time: 10 s, the same as
  # the other long moves (peak speed stays below 0.1 rad/s).
  - {phase: return, kind: move, to: initial, duration_s: 10.0}
