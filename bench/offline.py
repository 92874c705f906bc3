"""Offline runner throughput (control steps/s at B=1 and B=48) and the wall time of table3.

Steps/s: run_task_offline("drinking", seeds=range(B), time_scale=--time-scale) with only the
error recorded; control steps/s = loop iterations / wall, trial steps/s = that times B.
Table III: `python -m exo_bringup.experiments.table3 --trials 12` (4 methods x 12 trials,
full length) timed as a child process, with --jobs 1 and with one job per core; --quick
runs it at --quick-time-scale instead.
Usage: python bench/offline.py [--time-scale 0.1] [--quick] [--no-table3]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from _common import ROOT, write_result  # noqa: E402


def steps_per_s(batch: int, time_scale: float, control_period_s: float = 0.002) -> dict:
    from exo_bringup.experiments.offline import run_task_offline

    start = time.perf_counter()
    result = run_task_offline("drinking", seeds=range(batch), time_scale=time_scale, record=("error",))
    wall = time.perf_counter() - start
    steps = len(result.time_s)
    return {
        "batch": batch,
        "time_scale": time_scale,
        "steps": steps,
        "wall_s": round(wall, 3),
        "control_steps_per_s": round(steps / wall, 1),
        "trial_steps_per_s": round(steps * batch / wall, 1),
        "real_time_factor": round(steps * control_period_s / wall, 2),
    }


def table3_wall(time_scale: float, trials: int = 12, jobs: int = 1) -> dict:
    out = tempfile.mkdtemp(prefix="bench-table3-")
    cmd = [sys.executable, "-m", "exo_bringup.experiments.table3", "--trials", str(trials), "--out", out, "--quiet"]
    cmd += ["--time-scale", repr(time_scale), "--jobs", str(jobs)]
    start = time.perf_counter()
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    wall = time.perf_counter() - start
    if proc.returncode != 0:
        raise RuntimeError(f"table3 failed ({proc.returncode}): {proc.stderr[-2000:]}")
    return {"trials": trials, "time_scale": time_scale, "jobs": jobs, "out": out, "wall_s": round(wall, 1)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--time-scale", type=float, default=0.1, help="task length for the steps/s runs (short variant)")
    p.add_argument("--batches", type=int, nargs="+", default=[1, 48])
    p.add_argument("--quick", action="store_true", help="table3 at --quick-time-scale instead of full length")
    p.add_argument("--quick-time-scale", type=float, default=0.1)
    p.add_argument("--no-table3", action="store_true")
    args = p.parse_args(argv)
    result = {"steps": [steps_per_s(b, args.time_scale) for b in args.batches]}
    if not args.no_table3:
        scale = args.quick_time_scale if args.quick else 1.0
        # One process, then one per core (the CLI's default): the same numbers either way.
        result["table3"] = table3_wall(scale, jobs=1)
        result["table3_all_cores"] = table3_wall(scale, jobs=os.cpu_count() or 1)
    write_result("offline", result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
