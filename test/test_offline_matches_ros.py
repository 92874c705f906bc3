"""The offline runner is the real stack: one drinking trial run offline and through the full
ROS stack in lockstep (separate processes, real DDS) record the same controller states.

Both paths call the same JointController, ReferenceQueue, ExoSimulator, TaskRun and glove
schedule in the same order per cycle; the only differences are DDS and the nanosecond
stamps, which the offline runner reproduces. Agreement is asserted to 1e-9 rad / N m.
"""

from __future__ import annotations

import os
import subprocess

import numpy as np
import pytest

pytestmark = pytest.mark.ros

SEED = 5
TIME_SCALE = 0.1  # the drinking task in 6.8 s of sim time (0.05 trips the 2.5 rad/s elbow limit)
FIELDS = ("reference_position", "position", "error", "sliding_surface", "gravity_torque", "effort")


def _ros_states(bag):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    (path,) = bag.glob("*.mcap")
    out = {}
    with open(path, "rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        for _s, _c, _m, msg in reader.iter_decoded_messages(topics=["/exo/controller_state"]):
            ns = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
            out[ns] = {f: np.array(getattr(msg, f)) for f in FIELDS}
    return out


def test_offline_and_ros_lockstep_record_the_same_trial(tmp_path):
    from exo_bringup.experiments.offline import run_task_offline

    out = tmp_path / "ros"
    cmd = ["exo", "run", "drinking", "--controller", "fsmc", "--gravity", "partial", "--seed", str(SEED)]
    cmd += ["--time-scale", str(TIME_SCALE), "--out", str(out)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=dict(os.environ))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    ros = _ros_states(out / "bag")

    offline = run_task_offline("drinking", "fsmc", "partial", seeds=[SEED], time_scale=TIME_SCALE)
    stamps = np.round(offline.time_s * 1e9).astype(np.int64)
    common = [k for k, ns in enumerate(stamps) if int(ns) in ros]
    assert len(common) == len(stamps), f"ROS run lacks {len(stamps) - len(common)} of the offline cycles"
    worst = {}
    for field in FIELDS:
        ros_values = np.array([ros[int(stamps[k])][field] for k in common])
        diff = np.abs(ros_values - offline.fields[field][common, 0, :])
        worst[field] = float(diff.max())
    assert all(w <= 1e-9 for w in worst.values()), worst
    # The comparison is not vacuous: the trial moved and the controller worked.
    assert np.ptp(offline.fields["reference_position"][:, 0, :], axis=0).min() > 0.1
    assert np.abs(offline.fields["effort"]).max() > 1.0
