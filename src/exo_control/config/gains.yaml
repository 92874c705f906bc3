# Controller gains of exo_control (Teng, Gull, Bai 2020). Loaded by exo_control.gains.load_gains.
#
# Units: the paper's controller output u has no stated unit; this project reads it as a
# motor-driver command in "driver units" (joint torque = command_gain_nm_per_unit * u, see
# exo_planning/config/robot.yaml). k1: units/rad, k2: units s/rad, rho: units,
# lam (the membership slope lambda of eq. 19): 1/(rad/s), since S is in rad/s.
#
# k1, k2 are the sliding-surface gains of eq. (10) and the PD gains of eq. (13):
# u_eq = k1 e + k2 de, so k1 = kp and k2 = kd (Table II lists the same numbers for both).
# rho = 0 gives plain PD (the paper's tuning step 1).

exoskeleton:
  # T_s is not given in the paper. 500 Hz: the low-level loop runs on an Arduino Due with
  # encoder reads, FK/IK and trajectory sampling; 2 ms leaves room for that at 84 MHz and is
  # 20x faster than the arm's closed-loop bandwidth (a few Hz). The discrete derivative term
  # is far from its stability bound: kd_torque * T_s / J_eff = 0.22 * 10 N m s/rad * 0.002 s
  # / 0.035 kg m^2 = 0.12 at the elbow (bound 2), below 0.07 at the shoulder. Configurable.
  sampling_time_s: 0.002
  # Table II, per actuated joint (paper joint numbers 1, 3, 4).
  gains:
    shoulder_abduction: {k1: 11.0, k2: 0.44, rho: 0.8, lam: 2.0}   # joint 1
    shoulder_flexion: {k1: 18.0, k2: 1.08, rho: 0.8, lam: 2.0}     # joint 3
    elbow_flexion: {k1: 11.0, k2: 0.22, rho: 0.3, lam: 2.0}        # joint 4
  # Accepted ranges for gains set at run time (tuning, ROS parameters): a typo such as
  # k1 = 1100 would command 1100 * 10 N m per rad; the bounds refuse it. About 10x Table II.
  bounds:
    k1_max: 200.0
    k2_max: 20.0
    rho_max: 10.0
    lam_max: 200.0

# The 2-DOF benchmark of section IV (Slotine and Li's arm); here u is in N m.
benchmark_2dof:
  # The paper's figures come from a continuous-time simulation; kd = 400 sampled at 1 ms
  # destabilises joint 2 (docs/design-decisions.md, "Sampling time T_s"), 0.5 ms is stable.
  sampling_time_s: 0.0005
  gains:
    joint1: {k1: 600.0, k2: 400.0, rho: 5.0, lam: 200.0}
    joint2: {k1: 600.0, k2: 400.0, rho: 5.0, lam: 200.0}
  bounds:
    k1_max: 5000.0
    k2_max: 2000.0
    rho_max: 100.0
    lam_max: 2000.0
