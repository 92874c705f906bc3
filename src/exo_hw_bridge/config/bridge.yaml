# exo_hw_bridge: serial link to the exoskeleton's Arduino Due (Teng, Gull, Bai 2020, II.C).
# Read by exo_hw_bridge.calibration.load_bridge_config. Protocol: doc/protocol.md.
# Every value carries its unit; values the paper does not give say why they were chosen.

link:
  # The Due's native USB port (SerialUSB, CDC-ACM). A udev by-id path survives re-plugging
  # and re-enumeration better than /dev/ttyACM0, which may come back as ttyACM1.
  port: /dev/ttyACM0
  # Nominal only for SerialUSB (USB full speed moves ~1 MB/s whatever is set); it is the
  # real rate if the link is moved to a UART (Programming port or Serial1): 921600 baud
  # carries 92 kB/s, 3.6 x the 500 Hz traffic (doc/protocol.md section 9).
  baudrate: 921600
  # Seconds between re-open attempts after the port disappeared.
  reconnect_interval_s: 0.5
  # Host watchdog: the device is stale when no JOINT_STATE arrived for this long
  # (10 control periods at 500 Hz; the device's own watchdog is 50 ms).
  stale_timeout_s: 0.02

device:
  # Control period of the Due's loop, us (500 Hz). Fixed in the firmware; the host checks
  # it against FIRMWARE_VERSION.control_period_us.
  control_period_us: 2000
  # Device watchdog, ms: no TORQUE_CMD or HEARTBEAT for longer -> zero torque, motors off.
  # 50 ms = 25 missed commands at 500 Hz: far above scheduling jitter of a laptop, far
  # below the time an unpowered arm needs to fall noticeably (~0.1 rad in 50 ms from rest).
  watchdog_timeout_ms: 50
  # JOINT_STATE every N control periods (1 = 500 Hz).
  state_decimation: 1
  # Minimum time between two glove switches, ms (protects the BioServo's actuators from
  # chattering commands; an e-stop switches it off at once regardless).
  glove_min_switch_ms: 500
  # E-stop also switches the glove off (releases the grasp) and refuses glove-on.
  glove_off_on_estop: true
  # Host heartbeat period, s, sent when no torque command is being streamed.
  heartbeat_period_s: 0.02

calibration:
  # Torque quantum of TORQUE_CMD (int16), N m per count: 0.01 N m, so the int16 range is
  # +-327 N m, far beyond the 40/40/20 N m limits (4000/4000/2000 counts, the firmware's
  # defaults). Fixed in N m on purpose: robot.yaml's command_gain_nm_per_unit (the unit of
  # the paper's controller output, a calibration) can change without touching the wire or
  # the firmware. The firmware maps counts to PWM duty with EXO_DRIVER_FULL_SCALE_COUNTS.
  torque_nm_per_count: 0.01
  # Per actuated joint (robot.yaml actuated_joints order):
  #   counts_per_rev: encoder counts per joint revolution: a 512-line quadrature encoder
  #     (x4 decoding = 2048 counts per motor revolution) behind a 100:1 gearbox
  #     -> 204800 counts/rev, 30.7 urad per count;
  #   encoder_direction: +1 if counts increase with the DH angle, -1 otherwise;
  #   motor_direction: +1 if a positive driver command produces a positive DH torque;
  #   offset_rad: DH angle at encoder count 0. The Due's quadrature counters are zero at
  #     power-up, so the exoskeleton is powered up in the calibration pose: arm hanging,
  #     abduction 0, shoulder flexion theta3 = -pi/2, elbow extended (robot.yaml).
  joints:
    shoulder_abduction: {counts_per_rev: 204800, encoder_direction: 1, motor_direction: 1, offset_rad: 0.0}
    shoulder_flexion: {counts_per_rev: 204800, encoder_direction: 1, motor_direction: 1, offset_rad: -1.5707963267948966}
    elbow_flexion: {counts_per_rev: 204800, encoder_direction: 1, motor_direction: 1, offset_rad: 0.0}
