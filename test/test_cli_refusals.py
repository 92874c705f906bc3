"""`exo run` refuses bad input before anything starts: one line naming the value and what is
allowed, exit code 2, no traceback, nothing written (the --out folder is not created)."""

from __future__ import annotations

import subprocess

import pytest

from rosutil import ROOT

#: (arguments after `exo run`, a phrase the one-line refusal must contain)
REFUSALS = [
    (["drinkin"], "unknown task 'drinkin'; available tasks: drinking, eating"),
    (["drinking", "--time-scale", "-1"], "--time-scale -1.0: must lie in (0, 10]"),
    (["drinking", "--time-scale", "0"], "--time-scale 0.0: must lie in (0, 10]"),
    (["drinking", "--time-scale", "nan"], "--time-scale nan: must be a positive finite number"),
    (["drinking", "--time-scale", "inf"], "--time-scale inf: must be a positive finite number"),
    (["drinking", "--time-scale", "20"], "must lie in (0, 10]"),
    (["eating", "--time-scale", "0.1"], "velocity of shoulder_abduction"),  # beyond the admission limits
    (["drinking", "--user", "nobody"], "user profile 'nobody' not found"),
    (["drinking", "--controller", "asmc"], "--controller asmc needs the plant's regressor"),
    (["drinking", "--hardware", "serial"], "--hardware serial needs --port PORT"),
    (["drinking", "--hardware", "emulated", "--mode", "lockstep"], "--mode lockstep needs --hardware sim"),
    (["drinking", "--control-period", "-0.002"], "control period must be positive"),
    (["drinking", "--exit-after-task"], "--exit-after-task needs --gui"),
    (["drinking", "--gui-port", "9000"], "--gui-port needs --gui"),
    (["drinking", "--gui", "--gui-port", "70000"], "--gui-port 70000: a TCP port is 0 (any free one) to 65535"),
    (["drinking", "--namespace", "2nd_arm"], "--namespace '2nd_arm': a ROS namespace is names of letters"),
    (["drinking", "--namespace", "left//arm"], "--namespace 'left//arm': a ROS namespace"),
]


@pytest.mark.parametrize(("arguments", "phrase"), REFUSALS, ids=[" ".join(a) for a, _ in REFUSALS])
def test_bad_input_is_refused_in_one_line_before_anything_starts(tmp_path, arguments, phrase):
    out = tmp_path / "run"
    # 60 s: the CLI's imports on a loaded machine; a refusal itself takes no time
    done = subprocess.run(
        ["exo", "run", *arguments, "--out", str(out)], capture_output=True, text=True, timeout=60, cwd=ROOT
    )
    assert done.returncode == 2, done.stdout + done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and phrase in lines[0] and lines[0].startswith("exo run: "), done.stderr
    assert "Traceback" not in done.stdout + done.stderr
    assert not out.exists(), "a refused run wrote its output folder"


def test_an_out_that_is_a_file_is_refused(tmp_path):
    taken = tmp_path / "taken"
    taken.write_text("not a folder")
    done = subprocess.run(
        ["exo", "run", "drinking", "--out", str(taken)], capture_output=True, text=True, timeout=60, cwd=ROOT
    )
    assert done.returncode == 2 and done.stderr.strip() == (
        f"exo run: --out {taken} is a file, not a folder; choose another --out"
    ), done.stderr
    assert taken.read_text() == "not a folder"


def test_ctrl_c_stops_every_process_without_a_traceback(tmp_path):
    """Ctrl-C in the middle of a task (SIGINT to `exo run`, as a terminal sends it): exit 130,
    every node stopped and no traceback in any log, the bag closed (metadata.yaml written)."""
    import signal
    import time

    out, log = tmp_path / "run", tmp_path / "exo_run.txt"
    with log.open("w") as sink:
        proc = subprocess.Popen(
            ["exo", "run", "drinking", "--time-scale", "0.5", "--out", str(out)],
            stdout=sink,
            stderr=subprocess.STDOUT,
            cwd=ROOT,
            # a shell's background job ignores SIGINT; a terminal's foreground job does not
            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
        )
        # 90 s: start-up (about 5 s here) and the first phases on a loaded machine
        deadline = time.monotonic() + 90.0
        while "phase reach_grasp" not in log.read_text() and proc.poll() is None and time.monotonic() < deadline:
            try:  # wait on the run itself, a tenth of a second at a time, re-reading its output
                proc.wait(timeout=0.1)
            except subprocess.TimeoutExpired:
                pass
        assert proc.poll() is None and "phase reach_grasp" in log.read_text(), log.read_text()
        proc.send_signal(signal.SIGINT)
        code = proc.wait(timeout=60)  # the processes stop in order within their 10 s timeouts
    text = log.read_text()
    assert code == 130 and "interrupted; stopping every process" in text, text
    logs = {p.name: p.read_text() for p in (out / "logs").glob("*.log")}
    assert {"exo_sim.log", "joint_controller.log", "task_sequencer.log", "recorder.log"} <= set(logs)
    for name, content in [("exo run", text), *logs.items()]:
        assert "Traceback" not in content, f"{name}:\n{content[-3000:]}"
    assert (out / "bag" / "metadata.yaml").is_file()
