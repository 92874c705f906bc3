# Eating task (one spoonful): the paper names eating as the second ADL (section V.B)
# but gives no timeline. This one follows the drinking task's pattern: reach the
# spoon, grasp it with the glove, scoop from the plate, bring it to the mouth, hold
# while the user eats, put the spoon back, release it and return.
# Format: exo_planning/README.md ("Task files"). Frame 0 as in drinking.yaml: origin at
# the right shoulder, x0 lateral right, y0 up, z0 backward (forward is -z0), m.
name: eating
description: >
  One spoonful: 0-5 s hold, 5-10 s reach the spoon, 10-15 s close the glove, 15-20 s
  move to the plate, 20-23 s scoop (hold), 23-33 s bring the spoon to the mouth,
  33-41 s hold (eating), 41-49 s back to the spoon rest, 49-54 s open the glove,
  54-64 s return to the initial pose.
initial_pose: initial
glove_initial: open
poses:
  initial:
    # Forearm on the armrest (same as drinking.yaml).
    joints_rad: [0.0, -1.2, 1.4]
    description: forearm on the armrest
  spoon:
    # Spoon rest on the table to the right of the plate: 8 cm lateral, 22 cm below,
    # 42 cm in front of the shoulder (IK: abduction 20.0 deg, theta3 -79.3 deg, elbow
    # 93.4 deg).
    position_m: [0.08, -0.22, -0.42]
    description: spoon on its rest
  plate:
    # Centre of the plate, in front and slightly medial: 2 cm medial, 24 cm below,
    # 38 cm in front (the spoon tip is ahead of the grasp point). IK: abduction -4.8 deg
    # (slight adduction), theta3 -86.4 deg, elbow 100.2 deg.
    position_m: [-0.02, -0.24, -0.38]
    description: spoon in the plate
  mouth:
    # Spoon at the mouth: the grasp point is lower and further forward than for the
    # bottle because the spoon's bowl extends ahead of the hand: 10 cm medial, 5 cm
    # above, 27 cm in front of the shoulder (IK: abduction 63.4 deg, theta3 -50.2 deg,
    # elbow 131.1 deg).
    position_m: [-0.10, 0.05, -0.27]
    description: spoon at the mouth
steps:
  - {phase: initial_hold, kind: hold, duration_s: 5.0}
  - {phase: reach_spoon, kind: move, to: spoon, duration_s: 5.0}
  - {phase: grasp, kind: glove, command: close, duration_s: 5.0}
  - {phase: to_plate, kind: move, to: plate, duration_s: 5.0}
  - {phase: scoop, kind: hold, duration_s: 3.0}
  # The longest move (abduction 68 deg): 10 s keeps every joint below 0.23 rad/s.
  - {phase: to_mouth, kind: move, to: mouth, duration_s: 10.0}
  - {phase: eating, kind: hold, duration_s: 8.0}
  - {phase: to_release, kind: move, to: spoon, duration_s: 8.0}
  - {phase: release, kind: glove, command: open, duration_s: 5.0}
  - {phase: return, kind: move, to: initial, duration_s: 10.0}
