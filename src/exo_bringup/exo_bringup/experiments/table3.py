"""Table III / Fig. 8 of the paper on the simulated exoskeleton: four methods, 12 trials each.

    exo experiment table3 --trials 12 --out DIR [--time-scale S] [--seed-base N]
    exo experiment table3 --ros --trials 2 --out DIR      (spot check through `exo run`)
    python -m exo_bringup.experiments.table3 ...

Writes DIR/table3.json and DIR/fig8_rmse.png. table3.json maps each method name to
{joint name: {min, max, mean, variance, std, range}} of the per-trial RMSE (rad; variance
in rad^2), and holds the paper's numbers ("paper"), the per-trial RMSEs
("per_trial_rmse_rad"), the settings ("settings") and the run time ("timing").

Methods (section V.B; Table II gains for all):

* ``pd_full_gc``: PD (FSMC with rho = 0, the paper's tuning step 1) + full gravity
  compensation (exoskeleton + human arm, eq. 23);
* ``fsmc``: PD-based FSMC, no gravity compensation;
* ``fsmc_partial_gc``: FSMC + compensation of the exoskeleton links only;
* ``fsmc_full_gc``: FSMC + full compensation.
The payload (bottle) is never compensated.

Design choices (also in docs/calibration.md and REPRODUCTION.md):

* Trials: trial i of every method uses seed seed_base + i, i.e. the same simulated
  conditions (bottle mass in 0.4-0.65 kg, drink loss, human arm perturbation, friction,
  actuator gain error, disturbance: exo_sim.realism.draw_trials) for the four methods: a
  paired comparison, so differences between methods are not trial-to-trial noise. The
  paper's 12 hardware trials per method were separate executions; its spread comes from
  the real variation between them.
* One batch: all methods x trials run as ONE batched offline run (exo_bringup.experiments.
  offline, the code the ROS nodes run): the controller is FSMC with per-trial rho (0 for
  PD, which is exactly PD bit for bit) and per-trial gravity modes. The numbers of each
  trial equal a separate `run_task_offline(controller, gravity, seeds=[seed])` bit for bit
  (test_table3.py). The runner's steps between events run in one compiled loop
  (exo_bringup.experiments.fused), whose cost grows with the batch size; `jobs` splits the
  trials into that many contiguous chunks, one process each, with the same numbers bit for
  bit (each trial equals its run alone; test_table3.py compares 1 and 3 jobs). Each process
  pays its own interpreter start, imports and kernel loading (~0.9 s of CPU), more than the
  loop of all 48 trials costs (~0.6 s), so the CLI's default is one process (--jobs 0: one
  per CPU core; docs/benchmarks.md has the measured wall times).
* Safety: a trial whose supervisor left "ok" (a velocity trip, say; the state latches) is
  counted in "faulted_trials" and kept in the statistics (the hardware would have stopped
  the same way); the report names them.
* RMSE per trial and joint over the whole task (0 s to the end of the return move), the
  error e = q_d - q of the controller's state (encoder angle); statistics over the trials:
  min, max, mean, sample variance (ddof = 1, rad^2), std (ddof = 1) and range = max - min.
  The paper's "Variance of RMSE" column equals max - min in all twelve rows
  (docs/design-decisions.md): it is the range, and it is compared with our range, not our variance.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from exo_planning.robot_model import ACTUATED_JOINTS

#: Table III's methods: controller kind and gravity compensation mode.
METHODS = {
    "pd_full_gc": {"controller": "pd", "gravity": "full", "label": "PD + full gravity comp."},
    "fsmc": {"controller": "fsmc", "gravity": "none", "label": "FSMC"},
    "fsmc_partial_gc": {"controller": "fsmc", "gravity": "partial", "label": "FSMC + partial gravity comp."},
    "fsmc_full_gc": {"controller": "fsmc", "gravity": "full", "label": "FSMC + full gravity comp."},
}
METHOD_NAMES = tuple(METHODS)
#: The paper's joint numbers of ACTUATED_JOINTS.
PAPER_JOINT_NUMBER = {"shoulder_abduction": 1, "shoulder_flexion": 3, "elbow_flexion": 4}

#: Table III as printed (rad): min, max, average and the "variance" column (= max - min).
PAPER_TABLE_III = {
    "pd_full_gc": {
        "shoulder_abduction": (0.0301, 0.0351, 0.0333, 0.0050),
        "shoulder_flexion": (0.0364, 0.0524, 0.0448, 0.0160),
        "elbow_flexion": (0.0358, 0.0418, 0.0389, 0.0060),
    },
    "fsmc": {
        "shoulder_abduction": (0.0088, 0.0124, 0.0104, 0.0036),
        "shoulder_flexion": (0.0219, 0.0346, 0.0267, 0.0127),
        "elbow_flexion": (0.0084, 0.0105, 0.0093, 0.0021),
    },
    "fsmc_partial_gc": {
        "shoulder_abduction": (0.0079, 0.0097, 0.0088, 0.0018),
        "shoulder_flexion": (0.0094, 0.0178, 0.0130, 0.0084),
        "elbow_flexion": (0.0084, 0.0104, 0.0095, 0.0020),
    },
    "fsmc_full_gc": {
        "shoulder_abduction": (0.0070, 0.0094, 0.0082, 0.0024),
        "shoulder_flexion": (0.0081, 0.0127, 0.0102, 0.0046),
        "elbow_flexion": (0.0094, 0.0117, 0.0105, 0.0023),
    },
}

#: Speed target: the full 4 x 12 experiment, wall time of the batched run (s).
TARGET_WALL_TIME_S = 2.0


class Table3Error(ValueError):
    """Invalid experiment settings (trial count, time scale, methods); nothing was run."""


def paper_statistics() -> dict:
    """Table III as {method: {joint: {min, max, mean, variance_column, range}}} (rad)."""
    out = {}
    for method, rows in PAPER_TABLE_III.items():
        out[method] = {}
        for joint, (lo, hi, mean, var_col) in rows.items():
            out[method][joint] = {
                "joint_number": PAPER_JOINT_NUMBER[joint],
                "min": lo,
                "max": hi,
                "mean": mean,
                "variance_column": var_col,
                "range": round(hi - lo, 6),
            }
    return out


def rmse_statistics(values) -> dict:
    """min, max, mean, variance (ddof 1, rad^2), std (ddof 1, rad), range (max - min, rad)."""
    v = np.asarray(values, dtype=float)
    if v.ndim != 1 or v.size == 0:
        raise Table3Error(f"rmse_statistics: expected a non-empty 1-D array, got shape {v.shape}")
    var = float(np.var(v, ddof=1)) if v.size > 1 else 0.0
    return {
        "min": float(v.min()),
        "max": float(v.max()),
        "mean": float(v.mean()),
        "variance": var,
        "std": math.sqrt(var),
        "range": float(v.max() - v.min()),
        "n": int(v.size),
    }


@dataclass
class Table3Result:
    """Per-trial RMSE {method: (trials, 3) rad}, the seeds, settings and timings."""

    rmse: dict
    seeds: tuple
    settings: dict
    wall_time_s: float
    cpu_time_s: float
    extra: dict = field(default_factory=dict)
    safety: dict = field(default_factory=dict)  # {method: [final supervisor state per trial]}

    def statistics(self) -> dict:
        return {
            method: {joint: rmse_statistics(values[:, j]) for j, joint in enumerate(ACTUATED_JOINTS)}
            for method, values in self.rmse.items()
        }


def batch_layout(methods, seeds, gains):
    """(controller kind, per-trial gravity modes, per-trial rho (B, 3), seeds per trial).

    Trial index m * len(seeds) + i is method m with seed seeds[i]. PD trials are FSMC with
    rho = 0 (identical to PD bit for bit); all other gains are the GainSet's.
    """
    kinds = {METHODS[m]["controller"] for m in methods}
    if not kinds <= {"pd", "fsmc"}:
        raise Table3Error(f"only pd and fsmc methods can share a batch, got {sorted(kinds)}")
    kind = "pd" if kinds == {"pd"} else "fsmc"
    gravity, rho, all_seeds = [], [], []
    for m in methods:
        for s in seeds:
            gravity.append(METHODS[m]["gravity"])
            rho.append(np.zeros(3) if METHODS[m]["controller"] == "pd" else np.array(gains.rho))
            all_seeds.append(int(s))
    return kind, tuple(gravity), np.array(rho), tuple(all_seeds)


def _run_chunk(args):
    """The batch: (kind, gravity, rho, seeds, run kwargs, progress) -> ((B, 3) RMSE, (B,) safety states)."""
    from exo_bringup.experiments.offline import run_task_offline

    kind, gravity, rho, seeds, kwargs, progress = args
    trial_gains = {"rho": rho} if kind == "fsmc" else None
    result = run_task_offline(
        "drinking",
        controller=kind,
        gravity=gravity,
        seeds=seeds,
        trial_gains=trial_gains,
        record=("error",),
        progress=progress,
        **kwargs,
    )
    return result.rmse(), np.array(result.safety_states)


def _cpu_time_s() -> float:
    """CPU time of this process and of its finished children (the jobs' processes), s."""
    import resource

    own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def _run_chunks(kind, gravity, rho, seeds, kwargs, progress, jobs: int):
    """The batch split into `jobs` contiguous chunks, each run in its own process (spawned:
    nothing of this process's state, ROS included, is inherited); results in trial order."""
    if jobs == 1:
        return _run_chunk((kind, gravity, rho, seeds, kwargs, progress))
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    bounds = np.linspace(0, len(seeds), jobs + 1).round().astype(int)
    chunks = [
        (kind, gravity[a:b], rho[a:b], seeds[a:b], kwargs, None) for a, b in zip(bounds[:-1], bounds[1:], strict=True)
    ]
    with ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = [pool.submit(_run_chunk, chunk) for chunk in chunks]
        done = 0
        results = []
        for future in futures:
            results.append(future.result())
            done += 1
            if progress is not None:
                progress(done / jobs)
    return np.concatenate([r for r, _ in results]), np.concatenate([s for _, s in results])


def run_table3(
    trials: int = 12,
    seed_base: int = 0,
    time_scale: float = 1.0,
    methods=METHOD_NAMES,
    progress=None,
    uncertainty=None,
    model=None,
    gains=None,
    control_period_s: float = 0.002,
    jobs: int = 1,
) -> Table3Result:
    """Run the methods x trials of Table III as batched offline runs, `jobs` processes.

    progress: optional callable(fraction in [0, 1]). uncertainty / model / gains: override
    sim.yaml / robot.yaml / gains.yaml (the calibration search uses this). jobs: how many
    processes share the trials (1 = this process, one batch).
    """
    from exo_control.gains import load_gains
    from exo_planning.robot_model import load_robot_model

    if not (isinstance(trials, int) and trials >= 1):
        raise Table3Error(f"trials must be a positive integer, got {trials!r}")
    if not (isinstance(jobs, int) and jobs >= 1):
        raise Table3Error(f"jobs must be a positive integer, got {jobs!r}")
    if not (math.isfinite(time_scale) and time_scale > 0.0):
        raise Table3Error(f"time_scale must be positive, got {time_scale!r}")
    unknown = [m for m in methods if m not in METHODS]
    if unknown or not methods:
        raise Table3Error(f"unknown methods {unknown}; choose from {', '.join(METHOD_NAMES)}")
    gains = gains if gains is not None else load_gains()
    model = model if model is not None else load_robot_model()
    seeds = tuple(int(seed_base) + i for i in range(trials))
    kind, gravity, rho, all_seeds = batch_layout(methods, seeds, gains)
    kwargs = {
        "time_scale": time_scale,
        "control_period_s": control_period_s,
        "uncertainty": uncertainty,
        "model": model,
        "gains": gains,
    }
    wall0, cpu0 = time.perf_counter(), _cpu_time_s()
    batch = len(all_seeds)
    rmse, states = _run_chunks(kind, gravity, rho, all_seeds, kwargs, progress, min(jobs, batch))
    wall = time.perf_counter() - wall0
    cpu = _cpu_time_s() - cpu0
    per_method = {m: rmse[i * trials : (i + 1) * trials] for i, m in enumerate(methods)}
    safety = {m: [str(x) for x in states[i * trials : (i + 1) * trials]] for i, m in enumerate(methods)}
    settings = {
        "task": "drinking",
        "trials_per_method": trials,
        "seeds": list(seeds),
        "seed_base": int(seed_base),
        "time_scale": time_scale,
        "control_period_s": control_period_s,
        "batch": {"trials": batch, "controller": kind, "jobs": min(jobs, batch)},
        "methods": {m: dict(METHODS[m]) for m in methods},
        "gains": gains.as_dict(),
        "command_gain_nm_per_unit": dict(zip(ACTUATED_JOINTS, map(float, model.command_gain_nm_per_unit), strict=True)),
    }
    return Table3Result(per_method, seeds, settings, wall, cpu, safety=safety)


def table3_json(result: Table3Result, uncertainty=None) -> dict:
    """The table3.json document: method -> joint -> statistics, plus paper, settings, timing."""
    from exo_sim.simulator import load_sim_config

    unc = uncertainty if uncertainty is not None else load_sim_config()[1]
    doc = dict(result.statistics())
    doc["paper"] = paper_statistics()
    doc["per_trial_rmse_rad"] = {
        m: {joint: [float(x) for x in v[:, j]] for j, joint in enumerate(ACTUATED_JOINTS)}
        for m, v in result.rmse.items()
    }
    doc["safety_states"] = result.safety
    doc["faulted_trials"] = {m: sum(s != "ok" for s in v) for m, v in result.safety.items()}
    settings = dict(result.settings)
    settings["uncertainty"] = unc.to_mapping()
    settings["statistics"] = "per-trial RMSE over the whole task; variance and std with ddof = 1; range = max - min"
    settings["paper_variance_column"] = "equals max - min in every row: compare it with 'range'"
    doc["settings"] = settings
    doc["timing"] = {
        "wall_time_s": result.wall_time_s,
        "cpu_time_s": result.cpu_time_s,
        "target_wall_time_s": TARGET_WALL_TIME_S,
        "target_met": bool(result.wall_time_s <= TARGET_WALL_TIME_S),
    }
    doc.update(result.extra)
    return doc


def plot_fig8(doc: dict, path: Path) -> Path:
    """Fig. 8: mean RMSE per method and joint, error bars from min to max; sim beside paper."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    methods = [m for m in METHOD_NAMES if m in doc]
    joints = list(ACTUATED_JOINTS)
    width = 0.8 / max(1, len(methods))
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), sharey=True)
    colours = ["tab:red", "tab:blue", "tab:green", "tab:purple"]
    for ax, source, title in (
        (axes[0], {m: doc[m] for m in methods}, "this simulation"),
        (axes[1], {m: doc["paper"][m] for m in methods}, "paper, Table III (hardware)"),
    ):
        x = np.arange(len(joints))
        for i, m in enumerate(methods):
            means = np.array([source[m][j]["mean"] for j in joints])
            lo = means - np.array([source[m][j]["min"] for j in joints])
            hi = np.array([source[m][j]["max"] for j in joints]) - means
            ax.bar(
                x + (i - (len(methods) - 1) / 2) * width,
                means,
                width,
                yerr=np.vstack([lo, hi]),
                capsize=3,
                color=colours[i % len(colours)],
                label=METHODS[m]["label"],
            )
        ax.set_xticks(x, [f"joint {PAPER_JOINT_NUMBER[j]}\n{j}" for j in joints])
        ax.set_title(title)
        ax.grid(axis="y", alpha=0.3)
    axes[0].set_ylabel("RMSE (rad), bar = mean, whisker = min..max")
    axes[1].legend(fontsize=8)
    n = doc["settings"]["trials_per_method"] if "settings" in doc else "?"
    fig.suptitle(f"Fig. 8: RMSE of the drinking task, {n} trials per method")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


class ProgressBar:
    """A one-line progress bar on a stream (stderr): [#####.....]  50 %  12.3 s."""

    def __init__(self, label: str, stream=None, width: int = 30):
        self.label = label
        self.stream = stream if stream is not None else sys.stderr
        self.width = width
        self.start = time.perf_counter()
        self._last = -1

    def __call__(self, fraction: float) -> None:
        pct = int(max(0.0, min(1.0, fraction)) * 100)
        if pct == self._last:
            return
        self._last = pct
        filled = self.width * pct // 100
        bar = "#" * filled + "." * (self.width - filled)
        elapsed = time.perf_counter() - self.start
        self.stream.write(f"\r{self.label} [{bar}] {pct:3d} %  {elapsed:6.1f} s")
        if pct >= 100:
            self.stream.write("\n")
        self.stream.flush()


def run_ros_trials(methods, seeds, out: Path, time_scale: float, timeout_s: float = 1800.0) -> dict:
    """Spot check through the whole ROS stack: `exo run drinking ...` per method and seed.

    Returns {method: {seed: {"rmse_rad": {joint: RMSE}, "exit_code", ["note"]} or {"error":
    message}}} read from each run's report.json (exo_bringup.analysis). A run whose task
    failed (exit code 1, e.g. a safety stop) still has a report over the recorded part.
    """
    results: dict = {}
    for m in methods:
        results[m] = {}
        for seed in seeds:
            run_dir = Path(out) / "ros" / m / f"seed-{seed}"
            cmd = [
                sys.executable,
                "-m",
                "exo_bringup.cli",
                "run",
                "drinking",
                "--controller",
                METHODS[m]["controller"],
                "--gravity",
                METHODS[m]["gravity"],
                "--seed",
                str(seed),
                "--time-scale",
                repr(time_scale),
                "--out",
                str(run_dir),
            ]
            sys.stderr.write(f"exo run: {m} seed {seed} ...\n")
            try:
                proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s)
            except subprocess.TimeoutExpired:
                results[m][seed] = {"error": f"timed out after {timeout_s} s"}
                continue
            report = run_dir / "report.json"
            tail = (proc.stdout + "\n" + proc.stderr).strip().splitlines()[-6:]
            if not report.exists():
                results[m][seed] = {"error": f"exit {proc.returncode}: " + " | ".join(tail)}
                continue
            entry = {"rmse_rad": json.loads(report.read_text())["rmse_rad"], "exit_code": proc.returncode}
            if proc.returncode != 0:  # the task failed (e.g. a safety stop); the bag up to there is analysed
                entry["note"] = " | ".join(line.strip() for line in tail)
            results[m][seed] = entry
    return results


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="exo experiment table3", description=__doc__.splitlines()[0])
    p.add_argument("--trials", type=int, default=12, help="trials per method (paper: 12)")
    p.add_argument("--out", required=True, help="output folder (table3.json, fig8_rmse.png)")
    p.add_argument("--time-scale", type=float, default=1.0, help="scale every task duration (1 = Fig. 6)")
    p.add_argument("--seed-base", type=int, default=0, help="trial i uses seed seed_base + i")
    p.add_argument("--methods", nargs="+", default=list(METHOD_NAMES), choices=METHOD_NAMES)
    p.add_argument("--ros", action="store_true", help="also run the trials through `exo run` (slow spot check)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument(
        "--jobs", type=int, default=1, help="processes sharing the trials (0 = one per CPU core); same numbers"
    )
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    n = args.trials * len(args.methods)
    bar = None if args.quiet else ProgressBar(f"table3: {len(args.methods)} methods x {args.trials} trials")
    try:
        jobs = args.jobs if args.jobs > 0 else (os.cpu_count() or 1)
        result = run_table3(args.trials, args.seed_base, args.time_scale, tuple(args.methods), progress=bar, jobs=jobs)
    except Table3Error as exc:
        print(f"exo experiment table3: {exc}", file=sys.stderr)
        return 2
    if args.ros:
        ros = run_ros_trials(args.methods, result.seeds, out, args.time_scale)
        result.extra["ros_spot_check"] = {
            m: {
                str(seed): {
                    "ros": r,
                    "offline": dict(
                        zip(ACTUATED_JOINTS, map(float, result.rmse[m][list(result.seeds).index(seed)]), strict=True)
                    ),
                }
                for seed, r in per_seed.items()
            }
            for m, per_seed in ros.items()
        }
    doc = table3_json(result)
    (out / "table3.json").write_text(json.dumps(doc, indent=2) + "\n")
    fig = plot_fig8(doc, out / "fig8_rmse.png")
    print(f"Table III on the simulated exoskeleton ({n} trials, time scale {args.time_scale:g}):")
    print(f"{'method':<18}{'joint':<20}{'min':>9}{'max':>9}{'mean':>9}{'range':>9}   paper mean / range")
    for m in args.methods:
        for joint in ACTUATED_JOINTS:
            s, p = doc[m][joint], doc["paper"][m][joint]
            print(
                f"{m:<18}{joint:<20}{s['min']:9.4f}{s['max']:9.4f}{s['mean']:9.4f}{s['range']:9.4f}"
                f"   {p['mean']:.4f} / {p['range']:.4f}"
            )
    t = doc["timing"]
    status = "met" if t["target_met"] else "MISSED"
    print(f"wall time {t['wall_time_s']:.1f} s (CPU {t['cpu_time_s']:.1f} s); target {TARGET_WALL_TIME_S:g} s {status}")
    print(f"wrote {out / 'table3.json'} and {fig}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
