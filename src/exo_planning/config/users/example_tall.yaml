# An example of a taller user (about 1.90 m): one small file per user overrides the
# human block of robot.yaml. Lengths m, masses kg. Masses scale roughly with the body
# mass of a 90 kg adult (Winter: upper arm 2.8 %, forearm + hand 2.2 % of body mass,
# forearm length measured from the elbow to the grasp point in the hand, L_f).
name: example_tall
description: taller user (upper arm 0.36 m / 1.8 kg, forearm to grasp point 0.40 m / 1.1 kg)
human:
  upper_arm: {length_m: 0.36, mass_kg: 1.8, com_fraction: 0.436}
  forearm: {length_m: 0.40, mass_kg: 1.1, com_fraction: 0.430}
