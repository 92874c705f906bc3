# The one robot description of the wheelchair exoskeleton (Teng, Gull, Bai 2020).
# Read by exo_planning (kinematics, IK, URDF), exo_control (gravity compensation,
# limits) and exo_sim (plant dynamics). Loaded by exo_planning.robot_model.load_robot_model.
# Every value carries its unit; every value the paper does not give says why it was chosen.

name: aau_wheelchair_exoskeleton
# Order of the four DH joints. Joint 2 is passive and fixed (section II.A).
joint_names: [shoulder_abduction, shoulder_rotation, shoulder_flexion, elbow_flexion]
actuated_joints: [shoulder_abduction, shoulder_flexion, elbow_flexion]

# Table I, classic (distal) DH convention: T_{i-1,i} = Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i).
# Appendix I is exactly the product of these four rows in the classic form (see
# docs/design-decisions.md); a_i names which link length ("upper_arm" = L_u,
# "forearm" = L_f) or a number in m.
dh:
  - {alpha_rad: -1.5707963267948966, a: 0.0, d_m: 0.0}
  - {alpha_rad: 1.5707963267948966, a: 0.0, d_m: 0.0}
  - {alpha_rad: 0.0, a: upper_arm, d_m: 0.0}
  - {alpha_rad: 0.0, a: forearm, d_m: 0.0}

# Anatomical angle = DH angle + this offset, rad, per actuated joint (the clinician's
# angles, which the operator console shows beside the DH ones): shoulder flexion is 0 with
# the arm hanging at the side (theta3 = -90 deg); abduction and elbow flexion are the DH
# angles themselves.
anatomical_offset_rad:
  shoulder_abduction: 0.0
  shoulder_flexion: 1.5707963267948966
  elbow_flexion: 0.0

# Joint 2 (shoulder internal/external rotation) is fixed at 90 deg (section II.A).
fixed_joints:
  shoulder_rotation: 1.5707963267948966   # rad

# Base frame 0 (the paper does not give it; docs/design-decisions.md, "Base frame and gravity").
# Right arm. x0 points laterally (to the user's right), y0 points up, z0 points backward
# (posterior). Gravity is therefore along -y0. With this choice:
#   - theta3 = -pi/2, theta4 = 0 is the arm hanging at the side; theta3 = 0 is the upper
#     arm pointing forward, horizontal (shoulder flexion 90 deg);
#   - theta1 > 0 swings the arm outward (abduction) about the antero-posterior axis z0;
#   - theta3 increasing raises the arm forward (flexion); theta4 > 0 flexes the elbow.
# Gravity along z0 would leave joint 1 with no gravity torque at any pose.
gravity_m_s2: [0.0, -9.81, 0.0]

# Table IV. Exoskeleton links: mass in kg, length in m.
exoskeleton:
  upper_arm: {length_m: 0.33, mass_kg: 1.39, com_fraction: 0.5}
  forearm: {length_m: 0.17, mass_kg: 0.307, com_fraction: 0.5}
  # com_fraction: centre of mass along the link from its proximal joint, as a fraction
  # of the link length (not given by the paper). The exoskeleton links are aluminium
  # bars with the motor at the proximal joint housed in the base; a uniform bar (0.5)
  # is the documented choice.

# Default user: the Table IV subject. User profiles (config/users/*.yaml) override
# this block, so a different user is one small file.
human:
  upper_arm: {length_m: 0.33, mass_kg: 1.386, com_fraction: 0.436}
  forearm: {length_m: 0.37, mass_kg: 0.886, com_fraction: 0.430}
  # com_fraction from Winter's anthropometric table (upper arm 0.436, forearm 0.430 of
  # segment length from the proximal joint). The forearm length is the distance from
  # the elbow to the grasp point in the hand, which is also the kinematic L_f.

# Inertia about each segment's centre of mass: the paper gives none. Each segment is
# modelled as a slender rod about its transverse axes (m L^2 / 12) plus a small axial
# term (radius of gyration below) so that the inertia matrix stays positive definite.
inertia:
  axial_radius_of_gyration_m: 0.03

# Payload (bottle) at the grasp point, L_f from the elbow along the forearm.
payload:
  mass_range_kg: [0.4, 0.65]     # section V.B
  grasp_point: forearm_tip

# Joint position limits, rad (DH angles, see the base frame above). A range of motion
# for drinking and eating (not given in the paper): abduction -20..90 deg; flexion
# (DH theta3 = anatomical flexion - 90 deg) anatomical -30..150 deg; elbow 0..145 deg.
limits:
  position_rad:
    shoulder_abduction: [-0.3490658503988659, 1.5707963267948966]
    shoulder_flexion: [-2.0943951023931957, 1.0471975511965976]
    elbow_flexion: [0.0, 2.530727415391778]
  # Velocity trip, rad/s: slow assistive motion (the drinking task moves at < 0.5 rad/s).
  velocity_rad_s:
    shoulder_abduction: 2.0
    shoulder_flexion: 2.0
    elbow_flexion: 2.5
  # Trajectory admission (exo_planning.admission): a reference segment may ask for at
  # most these speeds, rad/s: 0.8 x the velocity trip above, so that a tracking overshoot
  # of 20 % does not trip it (the drinking task at full length peaks at 0.14 rad/s, at
  # time scale 0.1 at 1.38 rad/s).
  reference_velocity_rad_s:
    shoulder_abduction: 1.6
    shoulder_flexion: 1.6
    elbow_flexion: 2.0
  # ... and at most these accelerations, rad/s^2: a quarter of what the torque limit
  # leaves after gravity, over the largest inertia at the joint, with the heaviest bottle
  # ((40 - 14) / 0.69 = 38 at the shoulder, (20 - 4) / 0.125 = 129 at the elbow, from
  # this description's masses): the rest of the torque is for tracking and disturbances.
  reference_acceleration_rad_s2:
    shoulder_abduction: 10.0
    shoulder_flexion: 10.0
    elbow_flexion: 30.0
  # Largest step of the reference at a segment's start, rad: a segment must begin where
  # the reference in force is (the sequencer's segments join to within rounding); 0.01
  # rad is a 0.3 N m kick through Table II's largest proportional gain (shoulder flexion,
  # k1 = 18 units/rad at 1.66 N m/unit).
  reference_jump_rad: 0.01
  # Torque saturation at the joint, N m (a geared DC motor of this size class).
  torque_nm:
    shoulder_abduction: 40.0
    shoulder_flexion: 40.0
    elbow_flexion: 20.0
  # Soft position limit margin, rad: inside this margin from a limit, no torque that
  # drives further toward the limit is passed.
  soft_margin_rad: 0.05

# Actuator: the paper's controller output u has no stated unit (docs/design-decisions.md, "Unit of u").
# The project reads u as a motor-driver command in "driver units" and converts it to
# joint torque with command_gain_nm_per_unit. The gain is the single calibration of the
# simulator against Table III's PD + full gravity compensation row (docs/calibration.md).
# Calibrated (docs/calibration.md, stage per_joint): 10 N m/unit x (0.195, 0.166, 0.226).
# Was 10.0 on every joint (an assumed driver scale), which left PD + full compensation
# with 0.0045-0.007 rad RMSE against the paper's 0.033-0.045 rad.
actuator:
  command_gain_nm_per_unit:
    shoulder_abduction: 1.95
    shoulder_flexion: 1.66
    elbow_flexion: 2.26
