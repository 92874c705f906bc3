"""`exo analyze BAG [BAG ...] [--out DIR]`: tracking and torque metrics from recorded bags alone.

Per bag (analyze_bag), from /exo/controller_state and /exo/task/status:

- tracking error e = q_d - q per joint, rad: ControllerState.error (the controller's own
  e = q_d - q, the algorithm box's sign), or reference_position - position for samples whose
  error array is empty.
- RMSE = sqrt(mean_k e_k^2) (rad) over the samples of the task and of each phase. Samples are
  weighted equally: the controller publishes one ControllerState per control cycle, so at a
  constant control period this is the time-weighted RMSE the paper reports.
- max |e| (rad) over the same samples.
- torque total variation per second, TV = sum_k |tau_{k+1} - tau_k| / (t_end - t_start)
  (N m/s), of ControllerState.effort (the commanded joint torque after the supervisor): the
  chattering measure (a torque that switches sign every cycle has a huge TV; a smooth one
  has about 4 * amplitude * frequency).
- high-frequency torque energy share: the fraction of the energy of tau - mean(tau) above
  the cutoff (5 Hz by default; --cutoff-hz), from the discrete Fourier transform of the torque
  resampled on a uniform grid at the median sample interval (Parseval: one-sided spectrum,
  bins weighted 2 except DC and Nyquist). Voluntary arm motion of ADL tasks lies well below
  5 Hz; chattering of a switching controller at a control rate of hundreds of Hz lies above.
- phases: from /exo/task/status. A phase starts at the stamp of the first status reporting it
  (state "running") and ends at the stamp of the first status reporting anything else, so
  inner boundaries are known to one status period (the sequencer publishes at 10 Hz). The
  task window itself is exact: [stamp - elapsed, + duration] of the running statuses (see
  task_window). A bag without task status is analysed whole. A bag of several tasks (an
  `exo run --gui` session, where the operator starts more from the console) is analysed
  over its first task, the one `exo run` started (first_task); `later_tasks` counts the rest.
- time is header.stamp (the stamp of the joint state each cycle answered, sim time in
  simulation), not the recorder's receive time.

Across bags (table3): grouped by method = (ControllerState.controller, .gravity), per joint:
n, min, max, mean, variance (sample variance, ddof = 1, rad^2; 0 for a single bag) and range
(max - min) of the per-bag RMSE. The paper's Table III column "Variance of RMSE" equals
max - min in every row (docs/design-decisions.md): it is the range, reported here as `range`, beside the
true variance.

Outputs (main): DIR/report.json, DIR/report.md, DIR/figures/<bag>_tracking.png (reference vs
actual, error and torque per joint over time with phases shaded, like the paper's Fig. 7) and
DIR/figures/rmse_by_method.png (mean RMSE per joint and method with min-max bars and the
variance written on each bar, like Fig. 8).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass, fields, replace
from pathlib import Path

import numpy as np

DEFAULT_CUTOFF_HZ = 5.0
#: The stack's topics the analysis reads, relative: a bag of a namespaced stack holds them
#: under its namespace (bag.stack_topic finds them).
CONTROLLER_TOPIC = "exo/controller_state"
STATUS_TOPIC = "exo/task/status"


class AnalysisError(Exception):
    """A bag or a signal cannot be analysed as asked (no data, too short, bad cutoff, NaN)."""


# --------------------------------------------------------------------------------------------
# Metrics (pure numpy)
# --------------------------------------------------------------------------------------------


def _finite_2d(x, what: str) -> np.ndarray:
    x = np.asarray(x, dtype=float)
    if x.ndim == 1:
        x = x[:, None]
    if x.ndim != 2 or x.shape[0] == 0:
        raise AnalysisError(f"{what}: need a non-empty (N,) or (N, J) array, got shape {x.shape}")
    if not np.all(np.isfinite(x)):
        raise AnalysisError(f"{what}: {int(np.sum(~np.isfinite(x)))} non-finite values")
    return x


def rmse(error) -> np.ndarray:
    """Root mean square over samples (axis 0) of an (N,) or (N, J) error, same unit; (J,)."""
    e = _finite_2d(error, "rmse")
    return np.sqrt(np.mean(e * e, axis=0))


def max_abs(error) -> np.ndarray:
    """max_k |e_k| per column; (J,)."""
    return np.max(np.abs(_finite_2d(error, "max_abs")), axis=0)


def total_variation_rate(t, x) -> np.ndarray:
    """sum_k |x_{k+1} - x_k| / (t_{N-1} - t_0) per column (unit of x per second); (J,)."""
    t = np.asarray(t, dtype=float)
    x = _finite_2d(x, "total_variation_rate")
    if t.shape != (x.shape[0],) or x.shape[0] < 2:
        raise AnalysisError(f"total_variation_rate: need >= 2 samples with matching times, got {t.shape}, {x.shape}")
    duration = float(t[-1] - t[0])
    if not (duration > 0.0):
        raise AnalysisError(f"total_variation_rate: the samples span {duration} s")
    return np.sum(np.abs(np.diff(x, axis=0)), axis=0) / duration


def uniform_resample(t, x):
    """(t_u, x_u): x linearly interpolated on a uniform grid at the median sample interval."""
    t = np.asarray(t, dtype=float)
    x = _finite_2d(x, "uniform_resample")
    if t.shape != (x.shape[0],) or t.size < 4:
        raise AnalysisError(f"need >= 4 samples with matching times, got {t.shape}, {x.shape}")
    dt = float(np.median(np.diff(t)))
    if not (dt > 0.0):
        raise AnalysisError("sample times are not increasing")
    n = int(np.floor((t[-1] - t[0]) / dt + 1e-9)) + 1
    t_u = t[0] + dt * np.arange(n)
    return t_u, np.column_stack([np.interp(t_u, t, x[:, j]) for j in range(x.shape[1])])


def high_frequency_energy_share(t, x, cutoff_hz: float = DEFAULT_CUTOFF_HZ) -> np.ndarray:
    """Fraction (0..1) of the energy of x - mean(x) at frequencies above cutoff_hz, per column.

    x is resampled on a uniform grid (median interval dt); the one-sided DFT power
    |X_k|^2 (weight 2 for 0 < f_k < Nyquist, 1 at DC and Nyquist) is summed above the cutoff and
    divided by the total (Parseval). A constant signal has share 0. Raises AnalysisError when
    the cutoff is not below the Nyquist frequency 1 / (2 dt).
    """
    if not (np.isfinite(cutoff_hz) and cutoff_hz > 0.0):
        raise AnalysisError(f"cutoff must be a positive frequency, got {cutoff_hz!r} Hz")
    t_u, x_u = uniform_resample(t, x)
    dt = t_u[1] - t_u[0]
    nyquist = 0.5 / dt
    if cutoff_hz >= nyquist:
        raise AnalysisError(f"cutoff {cutoff_hz} Hz is not below the Nyquist frequency {nyquist:.3g} Hz")
    x_u = x_u - np.mean(x_u, axis=0)
    spectrum = np.fft.rfft(x_u, axis=0)
    freq = np.fft.rfftfreq(x_u.shape[0], dt)
    weight = np.full(freq.shape, 2.0)
    weight[0] = 1.0
    if x_u.shape[0] % 2 == 0:
        weight[-1] = 1.0
    power = weight[:, None] * np.abs(spectrum) ** 2
    total = np.sum(power, axis=0)
    high = np.sum(power[freq > cutoff_hz], axis=0)
    share = np.zeros_like(total)
    nonzero = total > 1e-300
    share[nonzero] = high[nonzero] / total[nonzero]
    return share


@dataclass(frozen=True)
class PhaseSegment:
    """One running phase of a task: [t_start, t_end) in s (header stamps)."""

    name: str
    index: int
    task: str
    t_start: float
    t_end: float


def phase_segments(status) -> list[PhaseSegment]:
    """Running phases from a TaskStatusSeries (bag.task_status_arrays), in time order.

    A new segment begins at each status that is running with a different (task, phase_index)
    than the previous status; it ends at the stamp of the next status that differs (another
    phase, or a terminal/idle state), or at the last running status when the bag ends first.
    """
    segments = []
    current = None
    for k in range(len(status)):
        running = str(status.state[k]) == "running"
        key = (str(status.task[k]), int(status.phase_index[k])) if running else None
        t = float(status.t[k])
        if current is not None and key != current[0]:
            segments.append(PhaseSegment(current[1], current[0][1], current[0][0], current[2], t))
            current = None
        if running and current is None:
            current = (key, str(status.phase[k]), t)
    if current is not None:
        segments.append(PhaseSegment(current[1], current[0][1], current[0][0], current[2], float(status.t[-1])))
    return segments


def first_task(status) -> tuple:
    """(the statuses up to the second task's first running status, how many tasks started after
    the first): the first task's statuses, and the idle or terminal ones around it."""
    running = np.asarray(status.state == "running")
    starts = np.flatnonzero(running & ~np.concatenate(([False], running[:-1])))
    if starts.size <= 1:
        return status, 0
    cut = int(starts[1])
    return type(status)(**{f.name: getattr(status, f.name)[:cut] for f in fields(status)}), int(starts.size - 1)


def task_window(status, segments) -> tuple:
    """(t0, t0 + duration) of the task, s: exact, not to one status period.

    Every running TaskStatus carries its stamp and the task time `elapsed` on the same clock,
    so t0 = stamp - elapsed (the median over the running statuses, against rounding); the
    task ends `duration` later. A task that ended early (canceled, aborted) ends at its last
    running status.
    """
    running = status.state == "running"
    t0 = float(np.median(status.t[running] - status.elapsed[running]))
    end = t0 + float(status.duration[running][-1])
    final = str(status.state[-1])
    if final != "succeeded":
        end = min(end, segments[-1].t_end)
    return t0, end


def _mask(t, segment: PhaseSegment, last: bool) -> np.ndarray:
    upper = t <= segment.t_end if last else t < segment.t_end
    return (t >= segment.t_start) & upper


def table3(results) -> dict:
    """Table III statistics of per-bag RMSE grouped by method.

    results: analyze_bag dicts. Returns {method: {"controller", "gravity", "n", "bags",
    "joints": {joint: {"min", "max", "mean", "variance", "range"}}}} (rad, variance rad^2,
    sample variance with ddof = 1, 0 for one bag).
    """
    groups: dict = {}
    for r in results:
        groups.setdefault(method_key(r["controller"], r["gravity"]), []).append(r)
    table = {}
    for method, rs in groups.items():
        joints = rs[0]["joint_names"]
        for r in rs[1:]:
            if r["joint_names"] != joints:
                raise AnalysisError(f"method {method}: bags disagree on joints: {joints} vs {r['joint_names']}")
        stats = {}
        for j in joints:
            v = np.array([r["rmse_rad"][j] for r in rs], dtype=float)
            stats[j] = {
                "min": float(v.min()),
                "max": float(v.max()),
                "mean": float(v.mean()),
                "variance": float(v.var(ddof=1)) if v.size > 1 else 0.0,
                "range": float(v.max() - v.min()),
            }
        table[method] = {
            "controller": rs[0]["controller"],
            "gravity": rs[0]["gravity"],
            "label": method_label(rs[0]["controller"], rs[0]["gravity"]),
            "n": len(rs),
            "bags": [r["bag"] for r in rs],
            "joints": stats,
        }
    return table


def method_key(controller: str, gravity: str) -> str:
    return f"{controller}+{gravity}"


def method_label(controller: str, gravity: str) -> str:
    """The paper's naming: "PD + full", "FSMC" (no compensation), "FSMC + partial", ..."""
    name = controller.upper() if controller else "?"
    return name if gravity in ("", "none") else f"{name} + {gravity}"


# --------------------------------------------------------------------------------------------
# One bag
# --------------------------------------------------------------------------------------------


@dataclass
class BagSeries:
    """What the metrics and the figures need from one bag."""

    bag: Path
    states: object  # bag.ControllerStateSeries
    status: object  # bag.TaskStatusSeries
    error: np.ndarray  # (N, J) rad
    error_source: str
    segments: list
    window: tuple  # (t_start, t_end) s
    window_source: str
    recovered: bool
    later_tasks: int = 0  # tasks the bag holds after the analysed one (first_task)


def tracking_error(states) -> tuple[np.ndarray, str]:
    """(N, J) e = q_d - q (rad): ControllerState.error, or reference_position - position where empty."""
    err = np.array(states.fields["error"], dtype=float)
    fallback = states.fields["reference_position"] - states.fields["position"]
    missing = ~np.isfinite(err)
    if not missing.any():
        return err, "ControllerState.error"
    err[missing] = fallback[missing]
    if not np.all(np.isfinite(err)):
        raise AnalysisError(
            f"{int(np.sum(~np.isfinite(err)))} samples have neither error nor reference_position/position"
        )
    return err, "ControllerState.error" if not missing.all() else "reference_position - position"


def load_series(path) -> BagSeries:
    from exo_bringup.bag import (
        BagError,
        bag_summary,
        controller_state_arrays,
        is_complete,
        mcap_files,
        read_messages,
        stack_topic,
        task_status_arrays,
    )

    path = Path(path)
    try:
        recovered = not all(is_complete(f) for f in mcap_files(path))
        recorded = bag_summary(path)
        controller_topic = stack_topic(recorded, CONTROLLER_TOPIC)
        status_topic = stack_topic(recorded, STATUS_TOPIC)
        controller_msgs, status_msgs = [], []
        for m in read_messages(path, [controller_topic, status_topic]):
            (controller_msgs if m.topic == controller_topic else status_msgs).append(m.msg)
        if not controller_msgs:
            raise AnalysisError(f"{path}: no {controller_topic} messages; nothing to analyse")
        states = controller_state_arrays(controller_msgs)
        status, later_tasks = first_task(task_status_arrays(status_msgs))
    except BagError as exc:
        raise AnalysisError(f"{path}: {exc}") from None
    error, source = tracking_error(states)
    segments = phase_segments(status) if len(status) else []
    if segments:
        window = task_window(status, segments)
        # The first phase starts at task time zero and the last one ends with the task.
        segments[0] = replace(segments[0], t_start=window[0])
        segments[-1] = replace(segments[-1], t_end=max(segments[-1].t_end, window[1]))
        window_source = "task_status"
    else:
        window = (float(states.t[0]), float(states.t[-1]))
        window_source = "whole_bag"
    return BagSeries(path, states, status, error, source, segments, window, window_source, recovered, later_tasks)


def _metrics(t, error, effort, joints, cutoff_hz=None) -> dict:
    out = {
        "samples": int(t.size),
        "t_start_s": float(t[0]),
        "t_end_s": float(t[-1]),
        "duration_s": float(t[-1] - t[0]),
        "rmse_rad": dict(zip(joints, rmse(error).tolist(), strict=True)),
        "max_abs_error_rad": dict(zip(joints, max_abs(error).tolist(), strict=True)),
    }
    if t.size >= 2 and t[-1] > t[0]:
        out["torque_total_variation"] = dict(zip(joints, total_variation_rate(t, effort).tolist(), strict=True))
    if cutoff_hz is not None:
        out["torque_high_frequency_share"] = dict(
            zip(joints, high_frequency_energy_share(t, effort, cutoff_hz).tolist(), strict=True)
        )
    return out


def _most_common(values) -> tuple[str, dict]:
    names, counts = np.unique(np.asarray(values, dtype=str), return_counts=True)
    tally = {str(n): int(c) for n, c in zip(names, counts, strict=True)}
    return str(names[int(np.argmax(counts))]), tally


def analyze_series(series: BagSeries, *, seed=None, cutoff_hz: float = DEFAULT_CUTOFF_HZ) -> dict:
    states, joints = series.states, list(series.states.joint_names)
    t = states.t
    effort = states.fields["effort"]
    if not np.all(np.isfinite(effort)):
        raise AnalysisError(f"{series.bag}: ControllerState.effort is missing in some samples")
    t0, t1 = series.window
    in_task = (t >= t0) & (t <= t1)
    if int(in_task.sum()) < 4:
        raise AnalysisError(f"{series.bag}: only {int(in_task.sum())} controller samples in the task window")
    whole = _metrics(t[in_task], series.error[in_task], effort[in_task], joints, cutoff_hz)
    controller, controller_tally = _most_common(states.controller[in_task])
    gravity, gravity_tally = _most_common(states.gravity[in_task])
    per_phase = {}
    names = [s.name for s in series.segments]
    for i, seg in enumerate(series.segments):
        mask = _mask(t, seg, i == len(series.segments) - 1)
        key = seg.name if names.count(seg.name) == 1 else f"{seg.name}#{seg.index}"
        entry = {"phase_index": seg.index, "t_start_s": seg.t_start, "t_end_s": seg.t_end}
        if mask.any():
            entry.update(_metrics(t[mask], series.error[mask], effort[mask], joints))
            entry["t_start_s"], entry["t_end_s"] = seg.t_start, seg.t_end
            entry["duration_s"] = seg.t_end - seg.t_start
        else:
            entry.update({"samples": 0, "duration_s": seg.t_end - seg.t_start})
        per_phase[key] = entry
    tasks = sorted({s.task for s in series.segments if s.task})
    final_state = str(series.status.state[-1]) if len(series.status) else ""
    return {
        "bag": str(series.bag),
        "seed": seed,
        "task": tasks[0] if len(tasks) == 1 else ",".join(tasks),
        "task_state": final_state,
        "controller": controller,
        "gravity": gravity,
        "method": method_key(controller, gravity),
        "controller_samples": controller_tally,
        "gravity_samples": gravity_tally,
        "joint_names": joints,
        "rmse_rad": whole["rmse_rad"],
        "max_abs_error_rad": whole["max_abs_error_rad"],
        "torque_total_variation": whole["torque_total_variation"],
        "torque_total_variation_unit": "N m/s",
        "torque_high_frequency_share": whole["torque_high_frequency_share"],
        "cutoff_hz": float(cutoff_hz),
        "window": {
            "source": series.window_source,
            "t_start_s": whole["t_start_s"],
            "t_end_s": whole["t_end_s"],
            "duration_s": whole["duration_s"],
            "samples": whole["samples"],
        },
        "error_source": series.error_source,
        "recovered_from_truncated_file": series.recovered,
        "later_tasks": series.later_tasks,
        "per_phase": per_phase,
    }


def analyze_bag(path, seed=None, *, cutoff_hz: float = DEFAULT_CUTOFF_HZ) -> dict:
    """Every metric of one bag (see the module docstring) as a JSON-ready dict.

    Keys: bag, seed, task, task_state, controller, gravity, method, joint_names, rmse_rad,
    max_abs_error_rad, torque_total_variation (N m/s), torque_high_frequency_share, cutoff_hz,
    window, error_source, per_phase {phase: {phase_index, t_start_s, t_end_s, duration_s,
    samples, rmse_rad, max_abs_error_rad, torque_total_variation}}; per-joint values are
    objects keyed by joint name.
    """
    return analyze_series(load_series(path), seed=seed, cutoff_hz=cutoff_hz)


# --------------------------------------------------------------------------------------------
# Reports
# --------------------------------------------------------------------------------------------


def _fmt(x: float) -> str:
    return f"{x:.4f}"


def report_markdown(results, table) -> str:
    lines = ["# Tracking report", ""]
    for r in results:
        joints = r["joint_names"]
        lines += [
            f"## {r['bag']}",
            "",
            f"task `{r['task'] or '-'}` ({r['task_state'] or 'no status'}), method {method_label(r['controller'], r['gravity'])}, "
            f"window {r['window']['duration_s']:.2f} s ({r['window']['samples']} samples, {r['window']['source']}), "
            f"seed {r['seed']}",
            "",
            f"| joint | RMSE (rad) | max abs e (rad) | torque TV (N m/s) | torque energy > {r['cutoff_hz']:g} Hz |",
            "|---|---|---|---|---|",
        ]
        for j in joints:
            lines.append(
                f"| {j} | {_fmt(r['rmse_rad'][j])} | {_fmt(r['max_abs_error_rad'][j])} | "
                f"{r['torque_total_variation'][j]:.2f} | {100 * r['torque_high_frequency_share'][j]:.2f} % |"
            )
        if r["per_phase"]:
            lines += ["", "RMSE per phase (rad):", "", "| phase | duration (s) | " + " | ".join(joints) + " |"]
            lines.append("|---|---|" + "---|" * len(joints))
            for name, p in r["per_phase"].items():
                cells = [_fmt(p["rmse_rad"][j]) if "rmse_rad" in p else "-" for j in joints]
                lines.append(f"| {name} | {p['duration_s']:.2f} | " + " | ".join(cells) + " |")
        lines.append("")
    if table:
        lines += [
            "## RMSE statistics per method (Table III)",
            "",
            "variance: sample variance of the per-trial RMSE (rad^2); range: max - min (what the paper's",
            '"Variance of RMSE" column holds).',
            "",
            "| method | n | joint | min | max | mean | variance | range |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for method in table.values():
            for j, s in method["joints"].items():
                lines.append(
                    f"| {method['label']} | {method['n']} | {j} | {_fmt(s['min'])} | {_fmt(s['max'])} | "
                    f"{_fmt(s['mean'])} | {s['variance']:.3e} | {_fmt(s['range'])} |"
                )
    return "\n".join(lines) + "\n"


def write_run_report(report: dict, out_dir, *, figures: bool = True) -> dict:
    """report.json, report.md and the tracking figure of one run into out_dir; the paths written."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {"json": out_dir / "report.json", "md": out_dir / "report.md"}
    paths["json"].write_text(json.dumps(report, indent=2) + "\n")
    paths["md"].write_text(report_markdown([report], {}))
    if figures:
        from exo_bringup.figures import tracking_figure

        series = load_series(report["bag"])
        paths["tracking"] = tracking_figure(series, out_dir / "figures" / "tracking.png")
    return paths


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="exo analyze", description="tracking and torque metrics from bags")
    parser.add_argument("bags", nargs="+", help="bag folders (or .mcap files)")
    parser.add_argument("--out", default="analysis", help="output folder (default: ./analysis)")
    parser.add_argument("--cutoff-hz", type=float, default=DEFAULT_CUTOFF_HZ, help="torque energy split, Hz")
    parser.add_argument("--no-figures", action="store_true", help="write report.json/report.md only")
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(sys.argv[1:] if argv is None else list(argv))
    out = Path(args.out)
    try:
        all_series = [load_series(b) for b in args.bags]
        results = [analyze_series(s, cutoff_hz=args.cutoff_hz) for s in all_series]
        table = table3(results)
    except AnalysisError as exc:
        print(f"exo analyze: {exc}", file=sys.stderr)
        return 1
    out.mkdir(parents=True, exist_ok=True)
    report = {"cutoff_hz": args.cutoff_hz, "bags": results, "methods": table}
    (out / "report.json").write_text(json.dumps(report, indent=2) + "\n")
    (out / "report.md").write_text(report_markdown(results, table))
    written = [out / "report.json", out / "report.md"]
    if not args.no_figures:
        from exo_bringup.figures import rmse_bar_figure, tracking_figure

        names = _unique_names([s.bag for s in all_series])
        for name, series in zip(names, all_series, strict=True):
            written.append(tracking_figure(series, out / "figures" / f"{name}_tracking.png"))
        written.append(rmse_bar_figure(table, out / "figures" / "rmse_by_method.png"))
    for r in results:
        cells = "  ".join(f"{j} {r['rmse_rad'][j]:.4f}" for j in r["joint_names"])
        print(f"{r['bag']}: {method_label(r['controller'], r['gravity'])}  RMSE (rad) {cells}")
    print("wrote " + ", ".join(str(p) for p in written))
    return 0


def _unique_names(paths) -> list[str]:
    names = []
    for p in paths:
        p = Path(p)
        base = p.name if p.is_dir() else p.stem
        if base in ("bag", ""):
            base = p.resolve().parent.name + "_" + base if base else p.resolve().parent.name
        name, k = base, 2
        while name in names:
            name, k = f"{base}_{k}", k + 1
        names.append(name)
    return names


if __name__ == "__main__":
    sys.exit(main())
