# The human subject of Table IV (Teng, Gull and Bai 2020, Appendix III): the same values
# as the human block of robot.yaml, so load_robot_model(user="default") equals the
# default model. Lengths m, masses kg; com_fraction from Winter's anthropometric table
# (upper arm 0.436, forearm 0.430 of the segment length from the proximal joint).
name: default
description: Table IV subject (upper arm 0.33 m / 1.386 kg, forearm to grasp point 0.37 m / 0.886 kg)
human:
  upper_arm: {length_m: 0.33, mass_kg: 1.386, com_fraction: 0.436}
  forearm: {length_m: 0.37, mass_kg: 0.886, com_fraction: 0.430}
