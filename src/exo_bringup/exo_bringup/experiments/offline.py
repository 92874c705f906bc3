"""The offline runner: an ADL task on the simulated exoskeleton without ROS, batched.

It executes the very code the ROS nodes execute, in the same order per control cycle:

- the task and its segments: exo_planning.tasks / exo_planning.sequencer.TaskRun (what the
  task sequencer node sends: every motion segment stamped with its start time, every glove
  command with its phase time; task time zero = sim time 0, as in a lockstep `exo run`);
- the controller: exo_control.controller.JointController fed through the same
  exo_control.reference.ReferenceQueue the controller node uses (holding the first measured
  pose until the first segment starts);
- the plant: exo_sim.simulator.ExoSimulator with the scene of exo_sim.scene and the glove
  applied by exo_sim.scene.apply_due_gloves at the first step at or after its stamp;
- time stamps go through the same nanosecond round trip as builtin_interfaces/Time.

Trials are batched (B = number of seeds): one vectorised controller and one vectorised
plant whose trial i has the random parameters that `exo run --seed seeds[i]` draws, so a
number measured here is a number of the real stack (test_offline_matches_ros checks it).

Per-trial methods (Table III in one batch): gravity may be a sequence of one mode per trial
and trial_gains {name: (B, 3)} overrides gains per trial (exo_control.controller); trials
(stacked exo_sim.realism.TrialParameters) replaces the per-seed draws (the calibration
search runs several uncertainty settings side by side).

Per step the runner calls controller.compute once with the measured state (the reference
sampled by the node's ReferenceQueue and segments, the step one compiled kernel call,
exo_control.kernel), applies the due glove commands and steps the simulator, as the ROS
nodes do. With fused=True (the default) the steps between two events run inside one
compiled loop (exo_bringup.experiments.fused) that calls the same kernels in the same
order, and each event's step (a segment's start, a glove command, the grasp, the last
step, any step off the controller's fast path) runs step by step as above; both ways
record the same numbers bit for bit (test_fused_offline.py).

Units: s, rad, rad/s, N m.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from exo_control.controller import CONTROLLER_STATE_FIELDS, JointController
from exo_control.gains import load_gains
from exo_control.reference import ReferenceQueue, segment_from_points, spline_points_ns
from exo_planning.glove import GloveSchedule
from exo_planning.robot_model import ACTUATED_JOINTS, load_robot_model
from exo_planning.stamps import ns_to_seconds, seconds_to_ns
from exo_planning.tasks import load_task
from exo_sim.realism import draw_trials, stack_trials
from exo_sim.scene import apply_due_gloves, apply_scene, task_scene
from exo_sim.simulator import ExoSimulator, load_sim_config

#: ControllerState fields recorded per step, (N, B, 3) each.
RECORDED = CONTROLLER_STATE_FIELDS


def ros_time(seconds: float) -> float:
    """seconds -> builtin_interfaces/Time (integer ns) -> seconds, as a subscriber sees it."""
    return ns_to_seconds(seconds_to_ns(seconds))


@dataclass
class OfflineResult:
    """Recorded arrays of one batched run. time_s (N,); every field (N, B, 3)."""

    task: str
    controller: str
    gravity: str
    seeds: tuple
    time_s: np.ndarray
    fields: dict
    payload_kg: np.ndarray  # (N, B)
    safety_states: tuple = ()  # final supervisor state per trial ("ok", "fault", ...): faults latch
    safety_counters: dict | None = None  # the supervisor's event counters (all trials)
    fused_steps: int = 0  # steps run inside the fused loop (the others step by step)

    def faulted(self) -> np.ndarray:
        """(B,) bool: trials whose safety supervisor left "ok" (velocity trip, limits, ...)."""
        return np.array([state != "ok" for state in self.safety_states], dtype=bool)

    def rmse(self) -> np.ndarray:
        """Root mean square tracking error per trial and joint over the whole task, (B, 3) rad."""
        return np.sqrt(np.mean(self.fields["error"] ** 2, axis=0))

    def max_abs_error(self) -> np.ndarray:
        return np.max(np.abs(self.fields["error"]), axis=0)

    def torque_total_variation(self) -> np.ndarray:
        """sum |tau(k+1) - tau(k)| / duration, (B, 3) N m/s."""
        effort = self.fields["effort"]
        duration = self.time_s[-1] - self.time_s[0]
        return np.sum(np.abs(np.diff(effort, axis=0)), axis=0) / duration


def step_times(t0: float, period_s: float, steps: int):
    """(sim times (N,) s, their integer ns (N,), ros_time of each (N,) s) of steps 0..N-1:
    ExoSimulator.time_s = t0 + k T_s, apply_due_gloves's seconds_to_ns and ros_time,
    element by element the same IEEE operations as the scalar expressions."""
    sim = t0 + np.arange(steps) * period_s
    ns = np.rint(sim * 1e9).astype(np.int64)
    return sim, ns, ns_to_seconds(ns)


#: Parsed configuration files by (what, file stamps, arguments): repeated runs in one process
#: (a calibration search, a bench) parse each YAML file once while it is unchanged.
_CONFIG_CACHE: dict = {}


def _file_stamp(path) -> tuple:
    """(path, mtime ns, size) of a file: a cached parse of it is valid while this holds."""
    st = Path(path).stat()
    return str(path), st.st_mtime_ns, st.st_size


def _cached_config(what: str, paths, arguments, load):
    """load(), memoised on the stamps of the files it reads and its arguments. The results
    are frozen dataclasses that the runner only reads."""
    key = (what, tuple(_file_stamp(path) for path in paths), arguments)
    if key not in _CONFIG_CACHE:
        if len(_CONFIG_CACHE) > 32:
            _CONFIG_CACHE.clear()
        _CONFIG_CACHE[key] = load()
    return _CONFIG_CACHE[key]


def _configuration(task: str, user, time_scale: float, model, gains):
    """(model, loaded task, sim config, default uncertainty, gains) from the package's files
    (robot.yaml, the task file, sim.yaml, gains.yaml), parsed once per process while the
    files are unchanged; a model or gains given by the caller are used as they are (a task
    is then resolved for that model afresh)."""
    from exo_control.gains import gains_config_path
    from exo_planning.robot_model import config_dir
    from exo_planning.tasks import task_path
    from exo_sim.realism import sim_config_path

    robot_file = config_dir() / "robot.yaml"
    if model is None:
        if user is None:
            model = _cached_config("robot", (robot_file,), (), load_robot_model)
        else:
            model = load_robot_model(user=user)
    if model is _CONFIG_CACHE.get(("robot", (_file_stamp(robot_file),), ())):
        files = (robot_file, task_path(task))
        loaded = _cached_config(
            "task", files, (task, time_scale), lambda: load_task(task, model, time_scale=time_scale)
        )
    else:
        loaded = load_task(task, model, time_scale=time_scale)
    sim_config, uncertainty = _cached_config("sim", (sim_config_path(),), (), load_sim_config)
    if gains is None:
        gains = _cached_config("gains", (gains_config_path(),), (), load_gains)
    return model, loaded, sim_config, uncertainty, gains


def trial_parameters(uncertainty, seeds):
    """Stacked TrialParameters; trial i is what a single run with seed seeds[i] draws."""
    return stack_trials(
        [
            type(single)(**{k: v[0] for k, v in vars(single).items()})
            for single in (draw_trials(uncertainty, int(s), 1) for s in seeds)
        ]
    )


def run_task_offline(
    task: str = "drinking",
    controller: str = "fsmc",
    gravity: str = "partial",
    seeds=(0,),
    time_scale: float = 1.0,
    user: str | None = None,
    control_period_s: float = 0.002,
    uncertainty=None,
    model=None,
    gains=None,
    record=True,
    progress=None,
    trial_gains=None,
    trials=None,
    fused: bool = True,
) -> OfflineResult:
    """Run `task` for every seed at once; returns the recorded ControllerState arrays.

    progress: optional callable(fraction) called about every 1 % of the task.
    record: True (every RECORDED field), False (none) or a sequence of field names (e.g.
    ("error",), enough for rmse()). gravity: a mode, or a sequence of one mode per trial. trial_gains: {name: (B, 3)}
    per-trial gain overrides (JointController). trials: stacked TrialParameters of B trials
    to use instead of the draws of `seeds` (which then only label the trials).
    fused: run the steps between events in the compiled loop (exo_bringup.experiments.fused);
    False runs every step through JointController.compute and ExoSimulator.step. The
    recorded numbers are the same either way.
    """
    from dataclasses import replace

    seeds = tuple(int(s) for s in seeds)
    batch = len(seeds)
    model, loaded, sim_config, default_uncertainty, gains = _configuration(task, user, time_scale, model, gains)
    sim_config = sim_config.with_control_period(control_period_s)
    uncertainty = uncertainty if uncertainty is not None else default_uncertainty
    if trials is None:
        trials = trial_parameters(uncertainty, seeds)
    elif trials.batch_size != batch:
        raise ValueError(f"trials: batch size {trials.batch_size} differs from the {batch} seeds")
    sim = ExoSimulator(model, uncertainty, sim_config, n_trials=batch, seed=seeds[0])
    measurement = sim.reset(loaded.initial_pose, seed=seeds[0], trials=trials)
    apply_scene(sim, task_scene(loaded))

    gains = replace(gains, sampling_time_s=control_period_s)
    if not isinstance(gravity, str):
        gravity = tuple(gravity)
    ctrl = JointController(
        model, gains, controller=controller, gravity=gravity, batch_shape=(batch,), trial_gains=trial_gains
    )
    from exo_planning.sequencer import TaskRun

    run = TaskRun(loaded, 0.0)
    reference = None
    gloves = GloveSchedule()
    steps = int(round(loaded.duration_s / control_period_s)) + 1
    times = np.empty(steps)
    if record is True:
        names = RECORDED
    elif not record:
        names = ()
    else:
        names = tuple(record)
        unknown = set(names) - set(RECORDED)
        if unknown:
            raise ValueError(f"record: unknown fields {sorted(unknown)}; choose from {', '.join(RECORDED)}")
    record_block = np.empty((len(names), steps, batch, 3))
    fields = {name: record_block[i] for i, name in enumerate(names)}
    payload = np.empty((steps, batch))
    every = max(1, steps // 100)
    glove_items = [item for item in run.due(run.end_time + 1.0) if item.kind == "glove"]
    runner = None
    k = 0
    while k < steps:
        if runner is not None and k < steps - 1:
            end, measurement, _ = runner.run_chunk(k, steps - 1, measurement)
            if end > k:
                times[k:end] = runner.times[k:end]
                if progress is not None:
                    for m in range(-(-k // every) * every, end, every):
                        progress(m / steps)
                k = end
                continue
        # One step as the nodes run it (also every event step of the fused runner).
        t = ros_time(measurement.time_s)
        for item in glove_items if k == 0 else ():
            gloves.add(seconds_to_ns(item.stamp_s), item.glove == "close")
        if reference is None:
            # Every trial starts from the same pose and the encoder has no noise, so the
            # first measured pose (what the controller node holds) is the same in each.
            first = measurement.position_rad
            if not np.all(first == first[0]):
                raise ValueError("trials must start from the same measured pose")
            reference = ReferenceQueue(first[0])
            for item in _trajectories(loaded):
                reference.add(item)
            ctrl.set_reference(reference)
        out = ctrl.compute(t, measurement.position_rad, measurement.velocity_rad_s)
        times[k] = t
        for name in names:
            fields[name][k] = getattr(out, name)
        payload[k] = sim.payload_kg
        if k == steps - 1:
            break
        apply_due_gloves(gloves, sim)
        measurement = sim.step(out.effort_nm)
        if progress is not None and k % every == 0:
            progress(k / steps)
        if fused and runner is None:
            runner = _fused_runner(ctrl, sim, reference, steps, glove_items, names, record_block, payload)
        k += 1
    if progress is not None:
        progress(1.0)
    status = ctrl.status
    return OfflineResult(
        loaded.name,
        controller,
        gravity,
        seeds,
        times,
        fields,
        payload,
        safety_states=tuple(status.trial_states),
        safety_counters=dict(status.counters),
        fused_steps=0 if runner is None else runner.fused_steps,
    )


def _fused_runner(ctrl, sim, reference, steps, glove_items, names, record_block, payload):
    """The FusedRunner of this run: the controller's time and the glove schedule's step of
    every event, the recorded fields' rows of control_step's block."""
    from exo_control.controller import CONTROLLER_STATE_ROWS

    from .fused import FusedRunner

    _sim_times, sim_ns, controller_times = step_times(sim._t0, sim.control_period_s, steps)
    # exo_sim.scene.apply_due_gloves sends a command at the first step whose start is at or after its stamp.
    glove_steps = sorted(
        {int(np.searchsorted(sim_ns, seconds_to_ns(item.stamp_s), side="left")) for item in glove_items}
    )
    rows = [CONTROLLER_STATE_ROWS[name] for name in names]
    return FusedRunner(ctrl, sim, reference, controller_times, glove_steps, rows, record_block, payload)


def _trajectories(task):
    """The segments the sequencer sends, as the controller node rebuilds them."""
    from exo_planning.sequencer import TaskRun

    run = TaskRun(task, 0.0)
    for item in run.due(run.end_time + 1.0):
        if item.kind == "trajectory":
            yield segment_from_points(*spline_points_ns(item.trajectory))


__all__ = ["ACTUATED_JOINTS", "OfflineResult", "run_task_offline", "ros_time"]
