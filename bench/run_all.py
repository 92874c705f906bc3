"""Runs every benchmark in order (the `make bench` target): pingpong, lockstep, realtime, offline,
controller and plant step, recorder, startup, trajectory admission. Lockstep and real time run with two processes and
composed (--both), with the recorder beside them; every result records the load average.

Each is a child process so one failure does not stop the rest; results are in bench/results/.
Usage: python bench/run_all.py [--quick]   (--quick: shorter runs, table3 at time scale 0.1)
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def plan(quick: bool) -> list:
    if quick:
        return [
            ["pingpong.py", "--duration", "5"],
            ["lockstep.py", "--duration", "10", "--pingpong-duration", "5", "--both"],
            ["realtime.py", "--duration", "15", "--both"],
            ["offline.py", "--quick"],
            ["controller_step.py", "--rounds", "3"],
            ["plant_step.py", "--rounds", "3"],
            ["recorder.py", "--duration", "3"],
            ["startup.py"],
            ["trajectory_admission.py", "--calls", "100"],
        ]
    return [
        ["pingpong.py"],
        ["lockstep.py", "--both"],
        ["realtime.py", "--both"],
        ["offline.py"],
        ["controller_step.py"],
        ["plant_step.py"],
        ["recorder.py"],
        ["startup.py"],
        ["trajectory_admission.py"],
    ]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true")
    args = p.parse_args(argv)
    failed = []
    for script, *rest in plan(args.quick):
        start = time.monotonic()
        code = subprocess.run([sys.executable, str(HERE / script), *rest]).returncode
        print(f"# {script}: exit {code} in {time.monotonic() - start:.0f} s", file=sys.stderr, flush=True)
        if code != 0:
            failed.append(script)
    if failed:
        print(f"# failed: {', '.join(failed)}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
