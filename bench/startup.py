"""Start-up time of `exo run`: from process start until it prints "all N nodes discovered".

Runs `exo run drinking --time-scale S --out DIR` (a short task), reads its stdout, notes the
wall time of the "all N nodes discovered in X s" line (and X, exo's own count from its
discovery start), then lets the run finish (or stops it after --timeout s).
Usage: python bench/startup.py [--repeats 1] [--time-scale 0.05]
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from _common import INSTALL, write_result  # noqa: E402

DISCOVERED = re.compile(r"all (\d+) nodes discovered in ([0-9.]+) s")


def exo_executable() -> str:
    found = shutil.which("exo")
    return found or str(INSTALL / "exo_bringup/lib/exo_bringup/exo")


def one_startup(time_scale: float, timeout_s: float) -> dict:
    out = tempfile.mkdtemp(prefix="bench-startup-")
    cmd = [exo_executable(), "run", "drinking", "--time-scale", repr(time_scale), "--out", out]
    start = time.monotonic()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    found = None
    lines = []
    try:
        for line in proc.stdout:
            lines.append(line.rstrip())
            m = DISCOVERED.search(line)
            if m and found is None:
                found = {"nodes": int(m.group(1)), "reported_s": float(m.group(2)), "wall_s": time.monotonic() - start}
            if time.monotonic() - start > timeout_s:
                break
        try:
            proc.wait(timeout=max(1.0, timeout_s - (time.monotonic() - start)))
        except subprocess.TimeoutExpired:
            pass
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGINT)
            try:
                proc.wait(15)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
    if found is None:
        raise RuntimeError("no 'all N nodes discovered' line; output:\n" + "\n".join(lines[-30:]))
    return {
        "nodes": found["nodes"],
        "until_discovered_s": round(found["wall_s"], 2),
        "exo_reported_s": found["reported_s"],
        "run_wall_s": round(time.monotonic() - start, 2),
        "returncode": proc.returncode,
        "out": out,
        "last_lines": lines[-4:],
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=1)
    p.add_argument("--time-scale", type=float, default=0.05)
    p.add_argument("--timeout", type=float, default=120.0, help="s per run")
    args = p.parse_args(argv)
    runs = [one_startup(args.time_scale, args.timeout) for _ in range(args.repeats)]
    write_result("startup", {"runs": runs, "until_discovered_s": [r["until_discovered_s"] for r in runs]})
    return 0


if __name__ == "__main__":
    sys.exit(main())
