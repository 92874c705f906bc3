"""The paper's tuning procedure (end of section III) run on the simulated exoskeleton.

    exo experiment tune --out DIR [--gravity full] [--seeds 2] [--time-scale 1] ...
    python -m exo_bringup.experiments.tuning_run --out DIR

Stage 1, per joint (exo_control.tuning.find_ultimate_gain + ziegler_nichols_pd): PD with
rho = 0; the joint's kd = 0 and its kp raised from kp_start by kp_factor, then bisected,
until the oscillation no longer decays (ultimate gain Ku, period Tu); classic ZN PD:
kp = 0.8 Ku, kd = kp Tu / 8. Each trial is a step experiment (step_experiment): the arm
holds the drinking task's initial pose with gravity compensation (the law engaged from the
first sample, no start-up crossfade), the tuned joint's reference steps by step_rad after
0.5 s of settling, the joints not yet tuned hold with their current gains; the error trace
of the tuned joint from the step on is analysed (analyse_oscillation). The external
disturbance is off in this experiment (an operator tunes with the user at rest): its slow
random torque would add zero crossings that are not the loop's oscillation; the encoder,
delay, friction, actuator and human-arm errors stay. Oscillations are measured above the
encoder's resolution: before analyse_oscillation the trace is shrunk by 1.5 counts (soft
dead band, shrink_trace), because P control through a quantised encoder with one sample of
delay keeps a +-1-count limit cycle (period ~30 ms, growth ~1) that is not the sustained
oscillation the ZN test looks for and would stop the search at a far too low "Ku".
Stage 2, per joint (exo_control.tuning.tune_rho): FSMC with the ZN gains; rho raised by
rho_step from 0 while the joint's RMSE on the drinking task (mean over --seeds trials)
improves by more than 1 %, stopping after 2 steps without improvement.

Everything runs on the offline simulator (exo_sim.simulator.ExoSimulator with sim.yaml's
realism, exo_control.controller.JointController), the code the ROS nodes run.

Speed: stage 2's evaluations are looked ahead in batches. When tune_rho asks for a rho
that is not cached, the next `lookahead` rho values of that joint's grid are run as one
batched offline run (per-trial rho, all other gains equal), and later requests are served
from the cache. Batched trials equal separate runs bit for bit, so the procedure and its
numbers are those of evaluating one rho at a time.

Gain bounds: the ultimate-gain search may need kp far above the run-time bounds of
gains.yaml (k1_max = 200); it uses --kp-max (default 5000 units/rad) with matching bounds.
Safety: the search drives the loop to sustained oscillation; simulator only, never on a
person (exo_control.tuning).

Writes DIR/tuning.json: the gains found per joint, Ku and Tu, every experiment in order
with its tracking error, and Table II for comparison.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from exo_control.gains import GAIN_NAMES, TABLE_II, GainBounds, GainSet, load_gains
from exo_control.names import GRAVITY_MODES
from exo_control.tuning import Response, find_ultimate_gain, tune_rho, ziegler_nichols_pd
from exo_planning.robot_model import ACTUATED_JOINTS

PAPER_JOINT_NUMBER = {"shoulder_abduction": 1, "shoulder_flexion": 3, "elbow_flexion": 4}


class StepReference:
    """q_d = pose, plus step_rad on one joint from step_time_s on (rad); dq_d = 0."""

    def __init__(self, pose, joint_index: int, step_rad: float, step_time_s: float):
        self._before = np.array(pose, dtype=float)
        self._after = self._before.copy()
        self._after[joint_index] += step_rad
        self._t_step = float(step_time_s)
        self._zero = np.zeros(3)

    def sample(self, t):
        q = self._after if t >= self._t_step else self._before
        return q.copy(), self._zero, self._zero


def step_experiment(
    gains: GainSet,
    joint_index: int,
    pose=(0.0, -1.2, 1.4),
    step_rad: float = 0.02,
    duration_s: float = 1.5,
    step_time_s: float = 0.5,
    gravity: str = "full",
    seed: int = 0,
    uncertainty=None,
    model=None,
    disturbance: bool = False,
) -> Response:
    """One PD step experiment on the simulator; Response(time_s, error (T, 3)) after the step.

    The controller runs "pd" (or "fsmc" when some rho > 0) with the given gains and no
    start-up crossfade; the arm starts at rest at `pose` (rad) with the bottle absent (the
    glove never closes); the step comes at step_time_s and the trace lasts duration_s after
    it. disturbance: keep sim.yaml's external disturbance (default off, see above).
    """
    from exo_control.controller import JointController
    from exo_planning.robot_model import load_robot_model
    from exo_sim.simulator import ExoSimulator, load_sim_config

    model = model if model is not None else load_robot_model()
    sim_config, default_unc = load_sim_config()
    sim_config = sim_config.with_control_period(gains.sampling_time_s)
    unc = uncertainty if uncertainty is not None else default_unc
    if not disturbance:
        unc = replace(unc, disturbance=replace(unc.disturbance, enabled=False))
    sim = ExoSimulator(model, unc, sim_config, n_trials=1, seed=seed)
    meas = sim.reset(np.asarray(pose, dtype=float), seed=seed)
    kind = "pd" if not np.any(gains.rho) else "fsmc"
    ctrl = JointController(model, gains, controller=kind, gravity=gravity, batch_shape=(1,), transfer_time_s=0.0)
    ctrl.set_reference(StepReference(pose, joint_index, step_rad, step_time_s))
    steps = int(round((step_time_s + duration_s) / gains.sampling_time_s))
    times = np.empty(steps)
    errors = np.empty((steps, 3))
    for k in range(steps):
        out = ctrl.compute(meas.time_s, meas.position_rad, meas.velocity_rad_s)
        times[k] = meas.time_s
        errors[k] = out.error[0]
        meas = sim.step(out.effort_nm)
    keep = times >= step_time_s
    return Response(times[keep], errors[keep])


def shrink_trace(error, deadband_rad: float) -> np.ndarray:
    """Soft dead band about the trace's final level: x = e - offset, sign(x) max(|x| - deadband, 0).

    error (T,) or (T, n) rad; offset = mean of the second half per joint (the level
    analyse_oscillation removes too). Inside the band the result is +0.0 (never -0.0, which
    analyse_oscillation's sign test would count as a crossing).
    """
    e = np.asarray(error, dtype=float)
    x = e - np.mean(e[e.shape[0] // 2 :], axis=0)
    return np.sign(x) * np.maximum(np.abs(x) - deadband_rad, 0.0) + 0.0


def encoder_resolution_rad(uncertainty=None) -> float:
    """One count of sim.yaml's joint encoder, rad (0 when the encoder model is off)."""
    from exo_sim.simulator import load_sim_config

    enc = (uncertainty if uncertainty is not None else load_sim_config()[1]).encoder
    return 2.0 * np.pi / enc.counts_per_revolution if enc.enabled else 0.0


class TaskEvaluator:
    """evaluate(gains) -> per-joint RMSE (rad) on the drinking task, batched with look-ahead.

    seeds: trials averaged per evaluation; grid: (rho_start, rho_step, rho_max). `joint` is
    the index of the joint being tuned (set by the caller): a request that is not cached
    runs one batch of the requested gains and that joint's next lookahead - 1 grid values
    of rho (the other gains as requested).
    """

    def __init__(self, seeds, time_scale, gravity, grid, lookahead=6, progress=None):
        self.seeds = tuple(int(s) for s in seeds)
        self.time_scale = float(time_scale)
        self.gravity = gravity
        self.rho_start, self.rho_step, self.rho_max = grid
        self.lookahead = int(lookahead)
        self.cache: dict = {}
        self.runs = 0
        self.trials_run = 0
        self.wall_s = 0.0
        self.progress = progress
        self.joint = 0

    @staticmethod
    def key(gains: GainSet):
        return tuple(float(x) for name in GAIN_NAMES for x in getattr(gains, name))

    def _batch(self, gains_list):
        from exo_bringup.experiments.offline import run_task_offline

        n = len(self.seeds)
        rows = {name: np.concatenate([np.tile(getattr(g, name), (n, 1)) for g in gains_list]) for name in GAIN_NAMES}
        wall = time.perf_counter()
        result = run_task_offline(
            "drinking",
            controller="fsmc",
            gravity=self.gravity,
            seeds=self.seeds * len(gains_list),
            time_scale=self.time_scale,
            gains=gains_list[0],
            record=("error",),
            trial_gains=rows,
            progress=self.progress,
        )
        self.wall_s += time.perf_counter() - wall
        self.runs += 1
        self.trials_run += n * len(gains_list)
        rmse = result.rmse()
        for i, g in enumerate(gains_list):
            self.cache[self.key(g)] = rmse[i * n : (i + 1) * n].mean(axis=0)

    def __call__(self, gains: GainSet) -> np.ndarray:
        key = self.key(gains)
        if key not in self.cache:
            batch = [gains]
            j = self.joint
            rho = float(gains.rho[j])
            k = round((rho - self.rho_start) / self.rho_step)
            if abs(self.rho_start + k * self.rho_step - rho) <= 1e-9:  # on the grid: look ahead
                for extra in range(1, self.lookahead):
                    r = self.rho_start + (k + extra) * self.rho_step  # tune_rho's own formula
                    if r > self.rho_max + 1e-12 * max(1.0, self.rho_max):
                        break
                    candidate = gains.with_joint(j, rho=min(r, self.rho_max))
                    if self.key(candidate) not in self.cache:
                        batch.append(candidate)
            self._batch(batch)
        return self.cache[key]


def step_record(step) -> dict:
    """A TuningStep as JSON: stage, joint, gains, RMSE per joint, oscillation, note."""
    osc = step.oscillation
    return {
        "stage": step.stage,
        "joint": step.joint,
        "gains": step.gains.as_dict()[step.joint],
        "rmse_rad": dict(zip(ACTUATED_JOINTS, map(float, step.rmse), strict=True)),
        "oscillation": None
        if osc is None
        else {
            "zero_crossings": osc.zero_crossings,
            "period_s": None if not np.isfinite(osc.period_s) else float(osc.period_s),
            "growth_per_period": None if not np.isfinite(osc.growth_per_period) else float(osc.growth_per_period),
        },
        "note": step.note,
    }


def run_tuning(
    seeds=(0, 1),
    time_scale: float = 1.0,
    gravity: str = "full",
    kp_start: float = 2.0,
    kp_factor: float = 1.5,
    kp_max: float = 5000.0,
    rel_tol: float = 0.02,
    step_rad: float = 0.02,
    duration_s: float = 1.5,
    rho_step: float = 0.1,
    rho_max: float = 3.0,
    lookahead: int = 6,
    joints=ACTUATED_JOINTS,
    log=None,
    progress=None,
) -> dict:
    """The procedure of exo_control.tuning.tune_gains, joint by joint, on the simulator.

    Same steps as tune_gains (stage 1 on every joint, then stage 2 on every joint) with the
    step experiment for stage 1 and the batched task evaluator for stage 2. Returns the
    tuning.json document.
    """
    log = log if log is not None else (lambda msg: None)
    base = load_gains()
    bounds = GainBounds(k1_max=float(kp_max), k2_max=max(base.bounds.k2_max, float(kp_max)), rho_max=max(rho_max, 1.0))
    gains = GainSet(base.joint_names, base.k1, base.k2, np.zeros(3), base.lam, base.sampling_time_s, bounds)
    steps: list = []
    ku, tu = {}, {}
    wall = time.perf_counter()

    deadband = 1.5 * encoder_resolution_rad()

    def stage1_evaluate_for(index):
        def evaluate(g):
            r = step_experiment(g, index, step_rad=step_rad, duration_s=duration_s, gravity=gravity)
            return Response(r.time_s, shrink_trace(r.error, deadband))

        return evaluate

    for name in joints:
        index = ACTUATED_JOINTS.index(name)
        start = len(steps)
        ku[name], tu[name] = find_ultimate_gain(
            stage1_evaluate_for(index), gains, name, kp_start, kp_factor, kp_max, rel_tol, record=steps
        )
        kp, kd = ziegler_nichols_pd(ku[name], tu[name])
        gains = gains.with_joint(name, k1=kp, k2=kd)
        for s in steps[start:]:
            log(f"  [{name}] {s.stage}: {s.note}")
        log(f"{name}: Ku = {ku[name]:.4g} units/rad, Tu = {tu[name]:.4g} s -> kp = {kp:.4g}, kd = {kd:.4g}")
    stage1_wall = time.perf_counter() - wall
    evaluator = TaskEvaluator(seeds, time_scale, gravity, (0.0, rho_step, rho_max), lookahead, progress)
    evaluator.joint = ACTUATED_JOINTS.index(joints[0])
    pd_rmse = evaluator(gains)
    log("PD with the ZN gains on the drinking task: RMSE " + ", ".join(f"{v:.4f}" for v in pd_rmse) + " rad")
    for name in joints:
        start = len(steps)
        evaluator.joint = ACTUATED_JOINTS.index(name)
        gains = tune_rho(evaluator, gains, name, 0.0, rho_step, rho_max, 0.01, 2, record=steps)
        for s in steps[start:]:
            log(f"  [{name}] {s.note}")
        log(f"{name}: rho = {gains.rho[ACTUATED_JOINTS.index(name)]:.3g}")
    final_rmse = evaluator(gains)
    table_ii = {j: TABLE_II[j] for j in ACTUATED_JOINTS}
    return {
        "gains": gains.as_dict(),
        "ultimate_gain_units_per_rad": ku,
        "ultimate_period_s": tu,
        "pd_zn_task_rmse_rad": dict(zip(ACTUATED_JOINTS, map(float, pd_rmse), strict=True)),
        "final_task_rmse_rad": dict(zip(ACTUATED_JOINTS, map(float, final_rmse), strict=True)),
        "table_ii": table_ii,
        "table_ii_implied_zn": {
            j: {"Ku": TABLE_II[j]["k1"] / 0.8, "Tu_s": 8.0 * TABLE_II[j]["k2"] / TABLE_II[j]["k1"]} for j in table_ii
        },
        "steps": [step_record(s) for s in steps],
        "settings": {
            "seeds": list(evaluator.seeds),
            "time_scale": time_scale,
            "gravity": gravity,
            "kp_start": kp_start,
            "kp_factor": kp_factor,
            "kp_max": kp_max,
            "rel_tol": rel_tol,
            "step_rad": step_rad,
            "step_duration_s": duration_s,
            "oscillation_deadband_rad": deadband,
            "step_experiment_disturbance": False,
            "rho_step": rho_step,
            "rho_max": rho_max,
            "lookahead": lookahead,
            "lam": dict(zip(ACTUATED_JOINTS, map(float, gains.lam), strict=True)),
        },
        "timing": {
            "wall_time_s": time.perf_counter() - wall,
            "stage1_wall_time_s": stage1_wall,
            "task_runs": evaluator.runs,
            "task_trials": evaluator.trials_run,
        },
    }


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="exo experiment tune", description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, help="output folder (tuning.json)")
    p.add_argument("--seeds", type=int, default=2, help="drinking-task trials averaged per stage-2 evaluation")
    p.add_argument("--time-scale", type=float, default=1.0, help="task time scale of stage 2")
    p.add_argument("--gravity", default="full", choices=GRAVITY_MODES)
    p.add_argument("--kp-start", type=float, default=2.0)
    p.add_argument("--kp-max", type=float, default=5000.0)
    p.add_argument("--step", type=float, default=0.02, help="reference step of the ZN experiment, rad")
    p.add_argument("--rho-step", type=float, default=0.1)
    p.add_argument("--rho-max", type=float, default=3.0)
    p.add_argument("--joints", nargs="+", default=list(ACTUATED_JOINTS), choices=ACTUATED_JOINTS)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    def log(msg):
        print(msg, flush=True)

    doc = run_tuning(
        seeds=tuple(range(args.seeds)),
        time_scale=args.time_scale,
        gravity=args.gravity,
        kp_start=args.kp_start,
        kp_max=args.kp_max,
        step_rad=args.step,
        rho_step=args.rho_step,
        rho_max=args.rho_max,
        joints=tuple(args.joints),
        log=log,
    )
    (out / "tuning.json").write_text(json.dumps(doc, indent=2) + "\n")
    print(f"\n{'joint':<20}{'kp':>10}{'kd':>10}{'rho':>8}   Table II kp / kd / rho")
    for j in args.joints:
        g, t = doc["gains"][j], TABLE_II[j]
        print(f"{j:<20}{g['k1']:10.4g}{g['k2']:10.4g}{g['rho']:8.3g}   {t['k1']:g} / {t['k2']:g} / {t['rho']:g}")
    print(f"wrote {out / 'tuning.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
