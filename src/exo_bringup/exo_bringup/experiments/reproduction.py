"""Regenerate REPRODUCTION.md: every number the paper reports beside the project's.

    python -m exo_bringup.experiments.reproduction [--out REPRODUCTION.md] [--work DIR]
        [--reuse] [--trials 12] [--time-scale 1] [--skip-tuning] [--skip-benchmark]

Runs (or, with --reuse, reads from DIR when present) the experiments behind the report:

* Table III / Fig. 8: exo_bringup.experiments.table3 (DIR/table3/table3.json, PNG);
* the 2-DOF benchmark of section IV: exo_bringup.experiments.benchmark_2dof.run_benchmark
  (DIR/benchmark/results.json; docs/benchmark-2dof.md gives its choices);
* the tuning procedure: exo_bringup.experiments.tuning_run (DIR/tuning/tuning.json);
* the calibration: read from DIR/calibration/calibration.json when it exists (the search
  itself is exo_bringup.experiments.calibration, run once; docs/calibration.md) and from
  the configuration files (robot.yaml's command gain, sim.yaml's realism values).

The report states where the simulation reproduces a claim and where it does not, with the
reason, and what the hardware would have to be like for the paper's numbers to hold.
Default DIR: runs/reproduction under the repository root (git-ignored).
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from exo_control.names import CONTROLLERS, GRAVITY_MODES
from exo_planning.robot_model import ACTUATED_JOINTS

from .table3 import METHOD_NAMES, METHODS, PAPER_JOINT_NUMBER, PAPER_TABLE_III, ProgressBar


def repository_root() -> Path:
    """The git checkout holding this file, or the current directory (installed package)."""
    here = Path(__file__).resolve()
    for parent in here.parents:
        if (parent / ".git").exists() and (parent / "src").is_dir():
            return parent
    return Path.cwd()


def _git_commit(root: Path) -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True, text=True)
        dirty = subprocess.run(["git", "status", "--porcelain"], cwd=root, capture_output=True, text=True)
    except OSError:
        return "unknown"
    if out.returncode != 0:
        return "unknown"
    return out.stdout.strip() + (" + uncommitted changes" if dirty.stdout.strip() else "")


def _number(x, digits=4) -> str:
    """x with `digits` decimals for a table cell; "n/a" for None or a non-finite value."""
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "n/a"
    return f"{x:.{digits}f}"


# --------------------------------------------------------------------------- physics summary
def gravity_load_summary(model=None, bottle_kg: float = 0.65) -> dict:
    """The torque FSMC must supply without / with partial / with full compensation (N m).

    Over the drinking task's poses (the hold poses; the bottle at the grasp, mouth and
    release poses): the largest |holding torque| per joint of the whole arm with the
    bottle, and of what each compensation mode leaves uncompensated.
    """
    from exo_control.gravity import GravityCompensator
    from exo_planning.robot_model import load_robot_model
    from exo_planning.tasks import load_task
    from exo_sim.dynamics import ArmDynamics, PlantParameters

    model = model if model is not None else load_robot_model()
    task = load_task("drinking", model)
    comp = GravityCompensator(model)
    rows = {}
    for name, q in task.poses.items():
        payload = 0.0 if name == task.initial_pose_name else bottle_kg
        dyn = ArmDynamics(PlantParameters.from_model(model, 1, payload_kg=payload))
        total = dyn.gravity_torques(np.asarray(q, dtype=float)[None, :])[0]
        rows[name] = {
            "payload_kg": payload,
            "none": total,
            "partial": total - comp.torque(q, "partial"),
            "full": total - comp.torque(q, "full"),
        }
    out = {}
    for mode in GRAVITY_MODES:
        out[mode] = np.max([np.abs(r[mode]) for r in rows.values()], axis=0)
    out["poses"] = rows
    return out


# --------------------------------------------------------------------------- sections
def _table3_section(doc: dict) -> list:
    lines = [
        f"## Table III and Fig. 8: the drinking task, 4 methods x {doc['settings']['trials_per_method']} trials",
        "",
        "RMSE of the joint tracking error over the whole drinking task (Fig. 6, "
        f"{doc['settings']['time_scale']:g} x the paper's durations), per trial; statistics over the trials. "
        "Paper: the hardware (Table III). Project: the simulated exoskeleton, offline runner "
        "(the code the ROS nodes run), trial i of every method with seed "
        f"{doc['settings']['seed_base']} + i (same bottle, human arm, friction, disturbance for the four methods).",
        "",
        '| method | joint | paper min | paper max | paper mean | paper "variance" | sim min | sim max '
        "| sim mean | sim range | sim variance (rad^2) | sim / paper mean |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for m in METHOD_NAMES:
        if m not in doc:
            continue
        for j in ACTUATED_JOINTS:
            p, s = doc["paper"][m][j], doc[m][j]
            lines.append(
                f"| {METHODS[m]['label']} | {PAPER_JOINT_NUMBER[j]} | {_number(p['min'])} | {_number(p['max'])} | {_number(p['mean'])} | "
                f"{_number(p['variance_column'])} | {_number(s['min'])} | {_number(s['max'])} | {_number(s['mean'])} | "
                f"{_number(s['range'])} | {s['variance']:.2e} | {s['mean'] / p['mean']:.2f} |"
            )
    faulted = doc.get("faulted_trials")
    if faulted is not None:
        bad = {m: n for m, n in faulted.items() if n}
        lines += [
            "",
            "Safety supervisor: "
            + (
                "every trial stayed in state ok (no velocity trip, no limit)."
                if not bad
                else "trials that left state ok (kept in the statistics; the hardware would have stopped too): "
                + ", ".join(
                    f"{METHODS[m]['label']}: {n} ({', '.join(sorted(set(doc['safety_states'][m]) - {'ok'}))})"
                    for m, n in bad.items()
                )
                + "."
            ),
        ]
    lines += [
        "",
        'The paper\'s "Variance of RMSE" column equals max - min in all twelve rows (e.g. '
        "0.0351 - 0.0301 = 0.0050): it is the range, so it is compared with the simulated range; "
        "the true sample variance (ddof = 1) is given as well and is two to three orders of "
        "magnitude smaller (it is in rad^2).",
        "",
    ]
    return lines


def claim_checks(doc: dict) -> list:
    """The qualitative claims of section V.B, each evaluated on the simulated Table III."""
    mean = {m: np.array([doc[m][j]["mean"] for j in ACTUATED_JOINTS]) for m in METHOD_NAMES if m in doc}
    rng = {m: np.array([doc[m][j]["range"] for j in ACTUATED_JOINTS]) for m in METHOD_NAMES if m in doc}
    pmean = {m: np.array([doc["paper"][m][j]["mean"] for j in ACTUATED_JOINTS]) for m in METHOD_NAMES}
    prng = {m: np.array([doc["paper"][m][j]["range"] for j in ACTUATED_JOINTS]) for m in METHOD_NAMES}
    checks = []

    def add(claim, paper_ok, sim_ok, detail):
        checks.append({"claim": claim, "paper": paper_ok, "simulation": sim_ok, "detail": detail})

    def joints(mask):
        return (
            ", ".join(str(PAPER_JOINT_NUMBER[j]) for j, ok in zip(ACTUATED_JOINTS, mask, strict=True) if ok) or "none"
        )

    if {"pd_full_gc", "fsmc"} <= set(mean):
        ok = mean["fsmc"] < mean["pd_full_gc"]
        add(
            "FSMC without gravity compensation beats PD with full compensation (mean RMSE, every joint)",
            bool(np.all(pmean["fsmc"] < pmean["pd_full_gc"])),
            bool(ok.all()),
            f"joints where it holds in the simulation: {joints(ok)}; sim FSMC / PD mean: "
            + ", ".join(f"{r:.2f}" for r in mean["fsmc"] / mean["pd_full_gc"]),
        )
        ok = rng["fsmc"] < rng["pd_full_gc"]
        add(
            "FSMC reduces the variation between trials (range) compared with PD",
            bool(np.all(prng["fsmc"] < prng["pd_full_gc"])),
            bool(ok.all()),
            f"joints where it holds in the simulation: {joints(ok)}",
        )
    if {"fsmc", "fsmc_partial_gc"} <= set(mean):
        ok = mean["fsmc_partial_gc"] < mean["fsmc"]
        pk = pmean["fsmc_partial_gc"] < pmean["fsmc"]
        add(
            "FSMC + partial compensation improves on FSMC alone",
            f"joints {joints(pk)} (joint 4: 0.0093 -> 0.0095)",
            bool(ok.all()),
            f"joints where it holds in the simulation: {joints(ok)}",
        )
    if {"fsmc_partial_gc", "fsmc_full_gc"} <= set(mean):
        rel = mean["fsmc_full_gc"] / mean["fsmc_partial_gc"] - 1.0
        prel = pmean["fsmc_full_gc"] / pmean["fsmc_partial_gc"] - 1.0
        similar = bool(np.all(np.abs(rel) < 0.25))
        add(
            "FSMC + full and FSMC + partial perform similarly (full: joints 1, 3 slightly lower, joint 4 "
            "slightly higher), so full compensation is not necessary",
            "yes (" + ", ".join(f"{100 * r:+.0f} %" for r in prel) + ")",
            similar,
            "full vs partial in the simulation: " + ", ".join(f"{100 * r:+.0f} %" for r in rel),
        )
    if {"pd_full_gc", "fsmc_full_gc"} <= set(mean):
        ok = mean["fsmc_full_gc"] < mean["pd_full_gc"]
        add(
            "FSMC + full compensation beats PD + full compensation",
            bool(np.all(pmean["fsmc_full_gc"] < pmean["pd_full_gc"])),
            bool(ok.all()),
            "sim FSMC + full / PD + full mean: "
            + ", ".join(f"{r:.2f}" for r in mean["fsmc_full_gc"] / mean["pd_full_gc"]),
        )
    return checks


def _claims_section(checks) -> list:
    lines = ["### The claims of section V.B on the simulated Table III", "", "| claim | paper | simulation | detail |"]
    lines.append("|---|---|---|---|")
    for c in checks:

        def word(v):
            return "yes" if v is True else "no" if v is False else str(v)

        lines.append(f"| {c['claim']} | {word(c['paper'])} | {word(c['simulation'])} | {c['detail']} |")
    return lines + [""]


def _benchmark_section(res: dict) -> list:
    lines = ["## Section IV: the 2-DOF benchmark (Figs. 4, 5)", ""]
    if not res:
        return lines + ["Not run (no results.json).", ""]
    s = res.get("settings", {})
    lines += [
        "Slotine-Li two-link arm, reference (22), kp = 600, kd = 400, rho = 5, lambda = 200; "
        f"controller sampled every {s.get('control_period_s', float('nan')) * 1e3:g} ms, RK4 plant at "
        f"{s.get('integration_step_s', float('nan')) * 1e3:g} ms, {s.get('duration_s', float('nan')):g} s, "
        f"metrics over t >= {s.get('metrics_start_s', float('nan')):g} s "
        "(exo_bringup.experiments.benchmark_2dof; docs/benchmark-2dof.md gives every choice).",
        "",
        "| method | case | paper error amplitude j1 / j2 (rad) | sim amplitude j1 / j2 (rad) | sim RMSE j1 / j2 "
        "(rad) | sim torque total variation j1 / j2 (N m/s) |",
        "|---|---|---|---|---|---|",
    ]
    paper = res.get("paper", {})
    for m in CONTROLLERS:
        if m not in res:
            continue
        for case in ("no_disturbance", "disturbance"):
            r = res[m][case]
            pa = paper.get(m, {}).get(case, {}).get("amplitude_rad")
            ptxt = " / ".join(_number(v) for v in pa) if pa else paper.get(m, {}).get("note", "not given")
            if m == "fsmc":
                ptxt = '"significantly smaller" than PD and ASMC; smooth torque'
            if m == "smc":
                ptxt = "not reported (the chattering baseline)"

            def pair(key, digits=4, r=r):
                v = r.get(key)
                return (
                    "diverged" if v is None or any(x is None for x in v) else " / ".join(_number(x, digits) for x in v)
                )

            lines.append(
                f"| {m.upper()} | {case.replace('_', ' ')} | {ptxt} | {pair('amplitude_rad')} | {pair('rmse_rad')} | "
                f"{pair('torque_total_variation', 0)} |"
            )
    lines.append("")
    pd = res.get("pd", {})
    fs = res.get("fsmc", {})
    asmc = res.get("asmc", {})
    notes = []
    if pd and fs:
        ratio = [
            fs[c]["amplitude_rad"][k] / pd[c]["amplitude_rad"][k]
            for c in ("no_disturbance", "disturbance")
            for k in (0, 1)
            if fs[c]["amplitude_rad"][k] and pd[c]["amplitude_rad"][k]
        ]
        if ratio:
            notes.append(
                f"FSMC / PD error amplitude: {min(ratio):.2f} to {max(ratio):.2f} over joints and cases. "
                "rho = 5 N m bounds the switching term, against a 100 N m disturbance and kp = 600: the "
                "switching term's integral action (rho lambda / 2 = 500 per unit of S) is what FSMC adds to PD."
            )
    if asmc and fs:
        ratio = [
            fs[c]["amplitude_rad"][k] / asmc[c]["amplitude_rad"][k]
            for c in ("no_disturbance", "disturbance")
            for k in (0, 1)
            if fs[c]["amplitude_rad"][k] and asmc[c]["amplitude_rad"][k]
        ]
        if ratio:
            notes.append(f"FSMC / ASMC error amplitude: {min(ratio):.2f} to {max(ratio):.2f}.")
    return lines + notes + [""]


def _calibration_section(cal: dict | None, model, unc) -> list:
    g = dict(zip(ACTUATED_JOINTS, map(float, model.command_gain_nm_per_unit), strict=True))
    lines = [
        "## Calibration of the simulator (once, against the PD + full compensation row only)",
        "",
        "Procedure and every number: docs/calibration.md (exo_bringup.experiments.calibration). "
        "Values in force for this report:",
        "",
        "| knob | value | file |",
        "|---|---|---|",
        "| command gain (unit of u), N m per driver unit, joints 1 / 3 / 4 | "
        + " / ".join(f"{g[j]:.3g}" for j in ACTUATED_JOINTS)
        + " | exo_planning/config/robot.yaml |",
        f"| bottle, full mass per trial, kg | {unc.payload.mass_range_kg[0]:g}-{unc.payload.mass_range_kg[1]:g} "
        "| exo_sim/config/sim.yaml |",
        f"| water drunk per trial (drawn), kg | {unc.payload.drink_loss_range_kg[0]:g}-"
        f"{unc.payload.drink_loss_range_kg[1]:g} | sim.yaml |",
        "| disturbance RMS, N m, joints 1 / 3 / 4 | "
        + " / ".join(f"{v:g}" for v in unc.disturbance.rms_nm)
        + " | sim.yaml |",
        f"| human arm mass / COM perturbation per trial | +-{unc.human.mass_perturbation:g} / "
        f"+-{unc.human.com_perturbation:g} | sim.yaml |",
        f"| actuator gain error per trial | +-{unc.actuator.gain_error:g} | sim.yaml |",
        "| Coulomb / viscous friction, joints 1 / 3 / 4 | "
        + " / ".join(f"{c:g}" for c in unc.friction.coulomb_nm)
        + " N m; "
        + " / ".join(f"{b:g}" for b in unc.friction.viscous_nm_s_rad)
        + " N m s/rad | sim.yaml |",
        "",
    ]
    if cal:
        val = (cal.get("validate") or {}).get("results") or []
        if val:
            s = val[0]["stats"]
            lines.append(
                "Validation run of the calibrated configuration (PD + full, "
                f"{len(val[0]['rmse'])} trials): mean RMSE "
                + " / ".join(_number(s[j]["mean"]) for j in ACTUATED_JOINTS)
                + " rad, range "
                + " / ".join(_number(s[j]["range"]) for j in ACTUATED_JOINTS)
                + f" rad (paper 0.0333 / 0.0448 / 0.0389, range 0.0050 / 0.0160 / 0.0060); fit factor "
                f"{val[0]['fit_factor']:.2f} (exp of the RMS log ratio over the row's 9 numbers).",
            )
            lines.append("")
        for stage in ("scan", "refine", "refine_spread", "per_joint"):
            block = cal.get(stage)
            if not block:
                continue
            best = min(block["results"], key=lambda r: r["loss"])
            lines.append(f"- stage {stage}: best {best['label']} (fit factor {best['fit_factor']:.2f})")
        lines.append("")
    return lines


def _tuning_section(tun: dict | None) -> list:
    lines = ["## Tuning (end of section III) vs Table II", ""]
    if not tun:
        return lines + ["Not run.", ""]
    lines += [
        "exo experiment tune: Ziegler-Nichols on each joint with rho = 0 (step experiment, "
        f"{tun['settings']['step_rad']:g} rad step, kd = 0, kp raised x{tun['settings']['kp_factor']:g} then "
        "bisected until the oscillation stops decaying), classic ZN PD kp = 0.8 Ku, kd = kp Tu / 8; then rho "
        f"raised in steps of {tun['settings']['rho_step']:g} while the drinking-task RMSE (gravity "
        f"{tun['settings']['gravity']}, {len(tun['settings']['seeds'])} trials) improved by > 1 %.",
        "",
        "| joint | Ku (units/rad) | Tu (s) | kp = k1 | kd = k2 | rho | Table II k1 / k2 / rho | "
        "Table II implies Ku / Tu |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for j in ACTUATED_JOINTS:
        if j not in tun["gains"] or j not in tun["ultimate_gain_units_per_rad"]:
            continue
        g, t, imp = tun["gains"][j], tun["table_ii"][j], tun["table_ii_implied_zn"][j]
        lines.append(
            f"| {PAPER_JOINT_NUMBER[j]} | {tun['ultimate_gain_units_per_rad'][j]:.3g} | {tun['ultimate_period_s'][j]:.3g} | "
            f"{g['k1']:.3g} | {g['k2']:.3g} | {g['rho']:.3g} | {t['k1']:g} / {t['k2']:g} / {t['rho']:g} | "
            f"{imp['Ku']:.3g} / {imp['Tu_s']:.3g} |"
        )
    pd, fin = tun["pd_zn_task_rmse_rad"], tun["final_task_rmse_rad"]
    lines += [
        "",
        "Drinking-task RMSE with the tuned gains: PD (rho = 0) "
        + " / ".join(_number(pd[j]) for j in ACTUATED_JOINTS)
        + " rad, FSMC with the tuned rho "
        + " / ".join(_number(fin[j]) for j in ACTUATED_JOINTS)
        + f" rad. {len(tun['steps'])} experiments; every one is in tuning.json with its tracking error.",
        "",
    ]
    return lines


def _sensitivity_section(cal_doc: dict, alt_doc: dict | None, alt_gain: float) -> list:
    if not alt_doc or not cal_doc:
        return []
    lines = [
        f"### Sensitivity: the same 48 trials with u read as {alt_gain:g} N m per unit",
        "",
        f"Not a calibration: the realism as calibrated, but the command gain set back to the pre-calibration "
        f"{alt_gain:g} N m/unit on every joint (rho G = 8 / 8 / 3 N m). Mean RMSE (rad):",
        "",
        "| method | joint | paper | calibrated G | G = " + f"{alt_gain:g}" + " |",
        "|---|---|---|---|---|",
    ]
    for m in METHOD_NAMES:
        if m not in cal_doc or m not in alt_doc:
            continue
        for j in ACTUATED_JOINTS:
            lines.append(
                f"| {METHODS[m]['label']} | {PAPER_JOINT_NUMBER[j]} | {_number(cal_doc['paper'][m][j]['mean'])} | "
                f"{_number(cal_doc[m][j]['mean'])} | {_number(alt_doc[m][j]['mean'])} |"
            )
    checks = claim_checks(alt_doc)
    held = [c["claim"] for c in checks if c["simulation"] is True]
    lines += [
        "",
        f"With G = {alt_gain:g}, {len(held)} of {len(checks)} qualitative claims hold"
        + (": " + "; ".join(held) if held else "")
        + ". The ordering of the methods depends on the unit of u; the PD row's magnitude fixes it.",
        "",
    ]
    return lines


def build_report(
    table3_doc, benchmark_doc, calibration_doc, tuning_doc, model, unc, meta, analysis, alt_doc=None, alt_gain=10.0
) -> str:
    """The REPRODUCTION.md text from the experiments' JSON documents."""
    lines = [
        "# Reproduction of Teng, Gull, Bai (2020) on this project's stack",
        "",
        f"Generated by `python -m exo_bringup.experiments.reproduction` on {meta['date']} "
        f"(commit {meta['commit']}); do not edit by hand. Inputs: {meta['inputs']}.",
        "",
    ]
    lines += discussion_summary(table3_doc, benchmark_doc, tuning_doc, model, unc, analysis, alt_doc, alt_gain)
    if table3_doc:
        lines += _table3_section(table3_doc)
        lines += _claims_section(claim_checks(table3_doc))
        lines += _sensitivity_section(table3_doc, alt_doc, alt_gain)
        t = table3_doc["timing"]
        lines += [
            f"Fig. 8: {meta.get('fig8', 'fig8_rmse.png')} (regenerated with the table). Wall time of the "
            f"{table3_doc['settings']['batch']['trials']}-trial experiment: {t['wall_time_s']:.1f} s "
            f"(CPU {t['cpu_time_s']:.1f} s, {table3_doc['settings']['batch'].get('jobs', 1)} process(es)); target "
            f"{t['target_wall_time_s']:g} s {'met' if t['target_met'] else 'missed'}"
            + ("" if t["target_met"] else " (see 'Speed' below)")
            + ".",
            "",
        ]
    lines += _benchmark_section(benchmark_doc)
    lines += _calibration_section(calibration_doc, model, unc)
    lines += _tuning_section(tuning_doc)
    lines += discussion_differences(table3_doc, benchmark_doc, tuning_doc, model, unc, analysis)
    lines += hardware_conditions(model, analysis)
    lines += speed_notes(table3_doc)
    return "\n".join(lines).rstrip() + "\n"


# The prose sections are functions of the numbers, so that a regenerated report stays true.
def discussion_summary(t3, bench, tun, model, unc, analysis, alt=None, alt_gain=10.0) -> list:
    from exo_control.gains import TABLE_II

    g = np.asarray(model.command_gain_nm_per_unit, dtype=float)
    rho_nm = g * np.array([TABLE_II[j]["rho"] for j in ACTUATED_JOINTS])
    lines = ["## Summary", ""]
    if t3:
        checks = claim_checks(t3)
        held = sum(1 for c in checks if c["simulation"] is True)
        pd = t3["pd_full_gc"]
        lines.append(
            "- Table III: the PD + full compensation row is the calibration target (sim mean "
            + " / ".join(_number(pd[j]["mean"]) for j in ACTUATED_JOINTS)
            + " rad vs paper 0.0333 / 0.0448 / 0.0389). Of the "
            f"{len(checks)} qualitative claims about the other rows, {held} hold in the simulation "
            "(table below); the FSMC rows are predictions, not fitted."
        )
        if all(m in t3 for m in METHOD_NAMES):
            ratio = {
                m: np.array([t3[m][j]["mean"] / t3["paper"][m][j]["mean"] for j in ACTUATED_JOINTS])
                for m in METHOD_NAMES[1:]
            }
            lines.append(
                "- The FSMC rows are not reproduced in magnitude: simulated / paper mean RMSE "
                + "; ".join(f"{METHODS[m]['label']} {r.min():.1f}-{r.max():.1f} x" for m, r in ratio.items())
                + f". With u worth {g.min():.2g}-{g.max():.2g} N m per unit (what the PD row requires), rho = 0.3-0.8"
                f" units is {rho_nm.min():.2g}-{rho_nm.max():.2g} N m, too little to hold the arm or the bottle, so"
                " FSMC's advantage over PD shrinks or reverses."
            )
    if alt:
        checks = claim_checks(alt)
        held = sum(1 for c in checks if c["simulation"] is True)
        pd = np.array([alt["pd_full_gc"][j]["mean"] for j in ACTUATED_JOINTS])
        paper_pd = np.array([alt["paper"]["pd_full_gc"][j]["mean"] for j in ACTUATED_JOINTS])
        lines.append(
            f"- Sensitivity, u read as {alt_gain:g} N m per unit: {held} of {len(checks)} claims hold (FSMC beats PD "
            "clearly), but PD + full then tracks to "
            + " / ".join(_number(v) for v in pd)
            + f" rad, {(paper_pd / pd).min():.1f}-{(paper_pd / pd).max():.1f} x better than the paper. No single reading of u reproduces both the PD row and the FSMC"
            " rows in this plant (see 'What the hardware would have to be like')."
        )
    if bench:
        pd = bench.get("pd", {})
        if pd:
            text = (
                "- 2-DOF benchmark: PD error amplitude "
                + " / ".join(_number(v) for v in pd["no_disturbance"]["amplitude_rad"])
                + " rad without and "
                + " / ".join(_number(v) for v in pd["disturbance"]["amplitude_rad"])
                + " rad with the disturbance (paper: about 0.04 / 0.09 on both joints)."
            )
            fs = bench.get("fsmc")
            if fs:
                r = [
                    fs[c]["amplitude_rad"][k] / pd[c]["amplitude_rad"][k]
                    for c in ("no_disturbance", "disturbance")
                    for k in (0, 1)
                ]
                text += (
                    f" FSMC's error is {min(r):.2f}-{max(r):.2f} x PD's: the paper's \"significantly smaller\" is not"
                    " reproduced by the faithful law (rho = 5 N m)."
                )
            lines.append(text)
    if tun:
        lines.append(
            "- Tuning: ZN on the simulator gives kp = "
            + " / ".join(f"{tun['gains'][j]['k1']:.3g}" for j in ACTUATED_JOINTS if j in tun["gains"])
            + ", kd = "
            + " / ".join(f"{tun['gains'][j]['k2']:.3g}" for j in ACTUATED_JOINTS if j in tun["gains"])
            + ", rho = "
            + " / ".join(f"{tun['gains'][j]['rho']:.3g}" for j in ACTUATED_JOINTS if j in tun["gains"])
            + " (Table II: 11 / 18 / 11, 0.44 / 1.08 / 0.22, 0.8 / 0.8 / 0.3)."
        )
    return lines + [""]


def discussion_differences(t3, bench, tun, model, unc, analysis) -> list:
    g = np.asarray(model.command_gain_nm_per_unit, dtype=float)
    from exo_control.gains import TABLE_II

    rho = np.array([TABLE_II[j]["rho"] for j in ACTUATED_JOINTS])
    k1 = np.array([TABLE_II[j]["k1"] for j in ACTUATED_JOINTS])
    load = analysis["gravity"]
    lines = [
        "## Why the numbers differ",
        "",
        "1. **The unit of u decides everything, and the paper does not give it.** The calibrated command gain G = "
        + " / ".join(f"{v:.3g}" for v in g)
        + " N m per unit makes Table II's kp = k1 a joint stiffness of "
        + " / ".join(f"{v:.3g}" for v in g * k1)
        + " N m/rad, and bounds FSMC's switching term at rho G = "
        + " / ".join(f"{v:.2g}" for v in g * rho)
        + " N m (joints 1 / 3 / 4). The PD row of Table III is an error of 0.03-0.045 rad under Table II's gains; "
        "in this plant that needs a stiffness of this order (the uncompensated bottle and the model errors are a few "
        "N m), which is what the calibration found.",
        "2. **Without gravity compensation FSMC must hold the arm with rho alone.** Over the drinking task's poses the "
        "largest holding torque is "
        + " / ".join(f"{v:.2g}" for v in load["none"])
        + " N m without compensation, "
        + " / ".join(f"{v:.2g}" for v in load["partial"])
        + " N m left by partial and "
        + " / ".join(f"{v:.2g}" for v in load["full"])
        + " N m (the bottle, 0.65 kg) left by full compensation. Where rho G is below these, the switching term "
        "saturates and the PD part carries the rest as a steady error (residual / (G k1)); FSMC's integral action "
        "(S contains k1 int(e)) only helps up to rho G.",
        "3. **Trial-to-trial spread.** The simulator draws the bottle, the human-arm model error, friction, the "
        "actuator gain and the disturbance per trial. The paper's 12 trials were, as far as the text says, one "
        "user (Table IV's subject) on one robot, so most of its model error is the same in every trial; the simulated range is a property of the chosen per-trial "
        "spreads (docs/calibration.md), not a measurement.",
        "4. **Friction is smoothed.** Coulomb friction is tanh(v / v_eps) with v_eps = "
        f"{unc.friction.smoothing_velocity_rad_s:g} rad/s so that the explicit 2 ms step is stable; real "
        "stiction (a dead band of Fc / kp under PD, removed by FSMC's integral) is not represented, and friction of "
        "several N m could not be tried without smoothing it into viscous damping (calibration scan).",
        "",
    ]
    if bench:
        lines += benchmark_discussion(bench)
    if tun:
        lines += tuning_discussion(tun)
    return lines


def _amp(res, method, case):
    try:
        return np.array(res[method][case]["amplitude_rad"], dtype=float)
    except (KeyError, TypeError, ValueError):
        return None


def benchmark_discussion(bench) -> list:
    """Item 5: what the 2-DOF benchmark reproduces, from its results."""
    pd0, pd1 = _amp(bench, "pd", "no_disturbance"), _amp(bench, "pd", "disturbance")
    fs0, fs1 = _amp(bench, "fsmc", "no_disturbance"), _amp(bench, "fsmc", "disturbance")
    as0, as1 = _amp(bench, "asmc", "no_disturbance"), _amp(bench, "asmc", "disturbance")
    text = "5. **2-DOF benchmark.**"
    if pd0 is not None and pd1 is not None:
        text += (
            f" PD: {pd0[0]:.3f} / {pd1[0]:.3f} rad on joint 1 without / with the disturbance, the paper's \"about 0.04 /"
            f' 0.09" (the check that plant and integration are right); joint 2 comes out smaller ({pd0[1]:.3f} /'
            f" {pd1[1]:.3f}), as with the textbook arm (docs/benchmark-2dof.md)."
        )
    if fs0 is not None and pd0 is not None and fs1 is not None and pd1 is not None:
        ratio = np.concatenate([fs0 / pd0, fs1 / pd1])
        verdict = "is not reproduced" if ratio.min() > 0.7 else "is reproduced in part"
        text += (
            f" FSMC vs PD: error amplitude ratio {ratio.min():.2f}-{ratio.max():.2f}, so the paper's \"significantly"
            f' smaller" FSMC error {verdict}: the switching term is bounded by rho = 5 N m while kp e alone is'
            f" 600 x {pd0[0]:.2f} = {600 * pd0[0]:.0f} N m and the disturbance is 100 N m; with lambda = 200 it"
            " saturates as soon as |S| > ~0.02 rad/s (lambda S / 2 = 2, an error of ~0.05 mrad through k2 e) and is"
            " then a constant 5 N m."
        )
    if as0 is not None and as1 is not None:
        text += (
            f" ASMC (the Slotine-Li stand-in for the unidentified reference [15], recalled textbook gains):"
            f" {as0[0]:.4f} / {as0[1]:.4f} rad without and {as1[0]:.4f} / {as1[1]:.4f} rad with the disturbance, against"
            " the paper's 0.0023 / 0.0048 and 0.0061 / 0.01: of the same kind (better than PD) but"
            f" {np.min(np.concatenate([as0 / [0.0023, 0.0048], as1 / [0.0061, 0.01]])):.0f}-"
            f"{np.max(np.concatenate([as0 / [0.0023, 0.0048], as1 / [0.0061, 0.01]])):.0f} x larger; [15]'s gains and"
            " adaptation law are unknown."
        )
    return [text, ""]


def tuning_discussion(tun) -> list:
    """Item 6: the tuning result against Table II, from tuning.json."""
    joints = [j for j in ACTUATED_JOINTS if j in tun["ultimate_gain_units_per_rad"]]
    if not joints:
        return []
    kp = np.array([tun["gains"][j]["k1"] for j in joints])
    t2 = np.array([tun["table_ii"][j]["k1"] for j in joints])
    tu = np.array([tun["ultimate_period_s"][j] for j in joints])
    tu2 = np.array([tun["table_ii_implied_zn"][j]["Tu_s"] for j in joints])
    fin = np.array([tun["final_task_rmse_rad"][j] for j in joints])
    best = np.array([min(v[j][2] for v in PAPER_TABLE_III.values()) for j in joints])
    return [
        "6. **Tuning.** On the simulator the ZN step test finds ultimate periods of "
        + " / ".join(f"{v:.3g}" for v in tu)
        + " s, where Table II implies "
        + " / ".join(f"{v:.2g}" for v in tu2)
        + " s (Tu = 8 k2 / k1), and gains "
        + f"{(kp / t2).min():.0f}-{(kp / t2).max():.0f} x Table II's. The simulated loop's only lags are one 2 ms "
        "sample of delay and the backward-difference derivative, against friction damping, so it tolerates far "
        "higher gains; with them the drinking task is tracked to "
        + " / ".join(f"{v:.4f}" for v in fin)
        + f" rad, {(best / fin).min():.1f}-{(best / fin).max():.1f} x better than the paper's best row. The paper's slow ultimate periods point to a loop with "
        "tens of ms of delay (the laptop-Arduino serial link, filtering) or a compliant transmission and human "
        "coupling, which limit the gains. rho rises while the RMSE keeps improving because, with G as calibrated, "
        "rho G (the bound of the integral action) stays below the uncompensated torques.",
        "",
    ]


def hardware_conditions(model, analysis) -> list:
    from exo_control.gains import TABLE_II

    load = analysis["gravity"]
    rho = np.array([TABLE_II[j]["rho"] for j in ACTUATED_JOINTS])
    k1 = np.array([TABLE_II[j]["k1"] for j in ACTUATED_JOINTS])
    need = load["none"] / rho
    g = np.asarray(model.command_gain_nm_per_unit, dtype=float)
    pd_mean = np.array([PAPER_TABLE_III["pd_full_gc"][j][2] for j in ACTUATED_JOINTS])
    torque = pd_mean * k1 * need
    return [
        "## What the hardware would have to be like for the paper's numbers to hold",
        "",
        "All four rows of Table III with Table II's gains need, together:",
        "",
        "- **A driver unit worth at least "
        + " / ".join(f"{v:.2g}" for v in need)
        + " N m (joints 1 / 3 / 4)**, so that rho G covers the holding torque FSMC must supply without "
        "compensation (max over the task's poses, with a 0.65 kg bottle: "
        + " / ".join(f"{v:.2g}" for v in load["none"])
        + " N m); below that FSMC alone cannot get near 0.01 rad. The calibrated G (from the PD row) is "
        + f"{(need / g).min():.1f}-{(need / g).max():.1f} x smaller, which is why the simulated FSMC rows fail.",
        "- **With such a G, PD's stiffness k1 G is "
        + " / ".join(f"{v:.3g}" for v in need * k1)
        + " N m/rad, so its 0.033 / 0.045 / 0.039 rad RMSE needs an RMS uncompensated torque of about "
        + " / ".join(f"{v:.2g}" for v in torque)
        + " N m that is the same in every trial** (the PD range is only 15-36 % of the mean) **and that FSMC's bounded "
        "integral action removes** (it is below rho G). Candidates: a gravity model that is wrong by that much (the "
        "real links with motors and brackets heavier than Table IV's masses, COM not where assumed: the paper's "
        "own section V.A), joint friction or stiction of a few N m in geared drives, the passive user's joint "
        "stiffness. The simulator's bottle (0.77 / 2.8 / 2.2 N m at most, only while held) and per-trial model "
        "errors are too small for that at G = 10 (its PD row is then several times too good, sensitivity table).",
        "- **Or the rows were not obtained with one u scaling** (gains retuned on the hardware beyond Table II), "
        "in which case no single plant reproduces them all.",
        "- **A slow loop**: Table II's ZN gains imply ultimate periods of 0.16-0.48 s, i.e. tens of ms of loop "
        "delay or a soft transmission; a 2 ms loop with a stiff drive (this simulator) oscillates faster and "
        "tolerates an order of magnitude more gain (tuning above).",
        "",
    ]


def speed_notes(t3) -> list:
    if not t3:
        return []
    t = t3["timing"]
    steps = int(round(68.0 * t3["settings"]["time_scale"] / t3["settings"]["control_period_s"])) + 1
    per_step = t["cpu_time_s"] / steps * 1e6
    lines = [
        "## Speed",
        "",
        f"{t3['settings']['batch']['trials']} trials in {t3['settings']['batch'].get('jobs', 1)} batched process(es), "
        f"{steps} control steps: CPU "
        f"{t['cpu_time_s']:.1f} s ({per_step:.0f} us per step for all trials together), wall {t['wall_time_s']:.1f} s "
        "on the shared 2-core machine. The steps between events run in one compiled loop over the controller's "
        "and the plant's kernels (exo_bringup.experiments.fused), so the cost grows with the batch size; "
        "`exo experiment table3 --jobs N` splits the trials over N processes with the same numbers; measurements "
        "in docs/benchmarks.md.",
        "",
    ]
    return lines


# --------------------------------------------------------------------------- driver
def _load(path: Path):
    return json.loads(path.read_text()) if path.exists() else None


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m exo_bringup.experiments.reproduction", description=__doc__.splitlines()[0]
    )
    p.add_argument("--out", help="report path (default: REPRODUCTION.md at the repository root)")
    p.add_argument("--work", help="experiment folder (default: runs/reproduction at the repository root)")
    p.add_argument("--reuse", action="store_true", help="read existing results in --work instead of re-running")
    p.add_argument("--trials", type=int, default=12)
    p.add_argument("--time-scale", type=float, default=1.0)
    p.add_argument("--benchmark-duration", type=float, default=10.0)
    p.add_argument("--skip-tuning", action="store_true")
    p.add_argument("--skip-sensitivity", action="store_true", help="no Table III run with G = 10 N m/unit")
    p.add_argument("--skip-benchmark", action="store_true")
    p.add_argument("--tuning-seeds", type=int, default=2)
    p.add_argument("--quiet", action="store_true")
    return p


def main(argv=None) -> int:
    from exo_planning.robot_model import load_robot_model
    from exo_sim.simulator import load_sim_config

    from . import table3 as t3mod

    args = build_parser().parse_args(argv)
    root = repository_root()
    out = Path(args.out) if args.out else root / "REPRODUCTION.md"
    work = Path(args.work) if args.work else root / "runs" / "reproduction"
    work.mkdir(parents=True, exist_ok=True)
    inputs = []

    t3_dir = work / "table3"
    t3_doc = _load(t3_dir / "table3.json") if args.reuse else None
    if t3_doc is None:
        t3_dir.mkdir(parents=True, exist_ok=True)
        bar = None if args.quiet else ProgressBar("table3")
        res = t3mod.run_table3(args.trials, 0, args.time_scale, progress=bar)
        t3_doc = t3mod.table3_json(res)
        (t3_dir / "table3.json").write_text(json.dumps(t3_doc, indent=2) + "\n")
        t3mod.plot_fig8(t3_doc, t3_dir / "fig8_rmse.png")
    inputs.append(str(t3_dir / "table3.json"))

    alt_doc = None
    alt_gain = 10.0
    if not args.skip_sensitivity:
        from dataclasses import replace

        a_dir = work / "table3_g10"
        alt_doc = _load(a_dir / "table3.json") if args.reuse else None
        if alt_doc is None:
            a_dir.mkdir(parents=True, exist_ok=True)
            alt_model = replace(load_robot_model(), command_gain_nm_per_unit=np.full(3, alt_gain))
            bar = None if args.quiet else ProgressBar(f"table3, G = {alt_gain:g}")
            res = t3mod.run_table3(args.trials, 0, args.time_scale, progress=bar, model=alt_model)
            alt_doc = t3mod.table3_json(res)
            (a_dir / "table3.json").write_text(json.dumps(alt_doc, indent=2) + "\n")
        inputs.append(str(a_dir / "table3.json"))

    bench = None
    if not args.skip_benchmark:
        b_dir = work / "benchmark"
        bench = _load(b_dir / "results.json") if args.reuse else None
        if bench is None:
            from exo_bringup.experiments.benchmark_2dof import run_benchmark

            if not args.quiet:
                print("running the 2-DOF benchmark ...", file=sys.stderr)
            bench = run_benchmark(b_dir, duration_s=args.benchmark_duration)
        inputs.append(str(b_dir / "results.json"))

    tun = None
    if not args.skip_tuning:
        u_dir = work / "tuning"
        tun = _load(u_dir / "tuning.json") if args.reuse else None
        if tun is None:
            from exo_bringup.experiments.tuning_run import run_tuning

            u_dir.mkdir(parents=True, exist_ok=True)
            log = (lambda msg: None) if args.quiet else (lambda msg: print(msg, file=sys.stderr))
            tun = run_tuning(seeds=tuple(range(args.tuning_seeds)), time_scale=args.time_scale, log=log)
            (u_dir / "tuning.json").write_text(json.dumps(tun, indent=2) + "\n")
        inputs.append(str(u_dir / "tuning.json"))

    cal = _load(work / "calibration" / "calibration.json")
    if cal is not None:
        inputs.append(str(work / "calibration" / "calibration.json"))
    model = load_robot_model()
    unc = load_sim_config()[1]
    analysis = {"gravity": gravity_load_summary(model)}
    meta = {
        "date": datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "commit": _git_commit(root),
        "inputs": ", ".join(_rel(p, root) for p in inputs),
        "fig8": _rel(str(t3_dir / "fig8_rmse.png"), root),
    }
    text = build_report(t3_doc, bench, cal, tun, model, unc, meta, analysis, alt_doc, alt_gain)
    out.write_text(text)
    print(f"wrote {out}")
    return 0


def _rel(path: str, root: Path) -> str:
    try:
        return str(Path(path).resolve().relative_to(root))
    except ValueError:
        return str(path)


if __name__ == "__main__":
    sys.exit(main())
