"""Calibrate the simulator's uncertainty model against Table III's PD + full compensation row.

    python -m exo_bringup.experiments.calibration --out DIR [--stage all|decompose|scan|refine|validate]

The procedure (docs/calibration.md has the numbers it produced and what was changed):

1. decompose: PD + full gravity compensation on the drinking task, 12 seeded trials, with
   each per-trial effect of exo_sim.realism alone (bottle, human-arm error, friction,
   actuator gain error, disturbance) on top of the always-on ones (encoder, 1-sample
   delay, armature, the tracking dynamics), to see what makes the error;
2. scan: one knob at a time over a log grid (command gain scale = the unit of u, friction
   scale, disturbance scale, human-arm perturbation), the others at their defaults; each
   value is fitted against the 9 numbers of the PD row (min, max, mean for joints 1, 3, 4);
3. refine: a small grid around the best knob of the scans (command gain x disturbance x
   the two readings of the bottle's 0.4-0.65 kg, REFINE_GRID);
3b. refine_spread: the same with the per-trial spread of the human-arm and actuator-gain
   errors reduced (one user on one robot in the paper; REFINE_SPREAD_GRID);
4. per_joint: one command gain factor per joint, interpolated from the refine grids' best
   row so that each joint's mean RMSE meets the paper's (the three drives may differ);
5. validate: the chosen values written to the configuration files, run through the real
   configuration loading path (run_table3 with the PD + full method only).

Only the PD + full row is used: the FSMC rows of Table III are predictions (table3.py).

Fit measure: loss = mean over the 9 numbers of ln(sim / paper)^2; exp(sqrt(loss)) is the
typical factor between simulation and paper ("fit factor", 1 = exact).

The command gain scale c multiplies robot.yaml's command_gain_nm_per_unit. For PD, whose
u = k1 e + k2 de is linear in the gains, c G u = G (c k1 e + c k2 de), so a scan runs it as
per-trial gains c k1, c k2 in one batch (equal up to rounding to changing G; validate
uses G itself). The friction scale multiplies Fc and b; above 1.5 the tanh smoothing
velocity v_eps grows with it (v_eps = 0.05 rad/s x scale / 1.5) so that the 2 ms explicit
step stays stable (h Fc / (v_eps M_min) < 2, exo_sim.simulator.friction_step_ratio); the
batch uses the v_eps of its largest friction scale.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from exo_planning.robot_model import ACTUATED_JOINTS

from .table3 import PAPER_TABLE_III, ProgressBar, rmse_statistics

#: The nine numbers the calibration fits: PD + full compensation, (min, max, mean) per joint.
TARGET = {
    joint: dict(zip(("min", "max", "mean"), PAPER_TABLE_III["pd_full_gc"][joint][:3], strict=True))
    for joint in ACTUATED_JOINTS
}
KNOB_NAMES = (
    "command_gain_scale",
    "friction_scale",
    "disturbance_scale",
    "human_perturbation",
    "actuator_gain_error",
    "payload_scale",
    "payload_mass_range_kg",
    "drink_loss_range_kg",
)
#: Section V.B, "During each trial, the weight of the bottle varies from 0.4-0.65 kg due to
#: water consumption", read two ways: "per_trial" (sim.yaml's default: each trial's full
#: bottle drawn in 0.4-0.65 kg, 0.10-0.25 kg drunk) and "within_trial" (every trial starts
#: with a nearly full 0.60-0.65 kg bottle and the user drinks it down to about 0.4 kg:
#: 0.17-0.21 kg drawn, ~1.2 x that drunk since drinking lasts ~18 s of the 15 s hold).
PAYLOAD_READINGS = {
    "per_trial": {"payload_mass_range_kg": None, "drink_loss_range_kg": None},
    "within_trial": {"payload_mass_range_kg": (0.60, 0.65), "drink_loss_range_kg": (0.17, 0.21)},
}
BASE_SMOOTHING_VELOCITY_RAD_S = 0.05
#: The command gain before calibration (robot.yaml had 10 N m per driver unit on every joint).
BASELINE_COMMAND_GAIN_NM_PER_UNIT = 10.0


#: sim.yaml's values before the calibration, for the knobs the calibration changed.
PRE_CALIBRATION = {
    "payload.mass_range_kg": (0.4, 0.65),
    "payload.drink_loss_range_kg": (0.10, 0.25),
    "human.mass_perturbation": 0.15,
    "human.com_perturbation": 0.15,
    "actuator.gain_error": 0.10,
    "disturbance.rms_nm": (0.3, 0.3, 0.15),
}


def baseline_uncertainty():
    """The realism settings the search starts from: exo_sim's dataclass defaults with the
    calibrated knobs set back to their pre-calibration values (PRE_CALIBRATION), i.e.
    sim.yaml as it was. Re-running the search reproduces docs/calibration.md's numbers."""
    from exo_sim.realism import UncertaintyConfig

    config = UncertaintyConfig()
    for key, value in PRE_CALIBRATION.items():
        block, name = key.split(".")
        config = replace(config, **{block: replace(getattr(config, block), **{name: value})})
    return config


def baseline_model():
    """robot.yaml's model with the pre-calibration command gain (10 N m/unit, all joints)."""
    from exo_planning.robot_model import load_robot_model

    model = load_robot_model()
    return replace(model, command_gain_nm_per_unit=np.full(3, BASELINE_COMMAND_GAIN_NM_PER_UNIT))


@dataclass(frozen=True)
class Knobs:
    """One setting of the calibration knobs (1 / None = sim.yaml / robot.yaml as they are).

    command_gain_scale: factor on the command gain (the unit of u); friction_scale: factor
    on Coulomb and viscous friction; disturbance_scale: factor on the disturbance RMS;
    human_perturbation: +-fraction of the human masses and COMs (None: sim.yaml's);
    actuator_gain_error: +-fraction of the gain ratio (None: sim.yaml's); payload_scale:
    factor on the bottle mass and drink rate (0 removes the bottle down to its empty
    mass, which the bottle model keeps as a floor while drinking); payload_mass_range_kg,
    drink_loss_range_kg: the full-bottle and drunk-mass ranges (None: sim.yaml's).
    command_gain_scale may be a 3-tuple (one factor per joint).
    """

    command_gain_scale: float | tuple = 1.0
    friction_scale: float = 1.0
    disturbance_scale: float = 1.0
    human_perturbation: float | None = None
    actuator_gain_error: float | None = None
    payload_scale: float = 1.0
    payload_mass_range_kg: tuple | None = None
    drink_loss_range_kg: tuple | None = None
    name: str = ""

    def label(self) -> str:
        if self.name:
            return self.name
        parts = []
        for name in KNOB_NAMES:
            value = getattr(self, name)
            default = Knobs.__dataclass_fields__[name].default
            if name != "name" and value != default:
                text = f"{value:g}" if isinstance(value, float) else "/".join(f"{v:g}" for v in value)
                parts.append(f"{name.replace('_scale', '')}={text}")
        return ", ".join(parts) or "defaults"


def smoothing_velocity(friction_scale: float) -> float:
    """v_eps (rad/s) used for a friction scale: 0.05, grown above a scale of 1.5 (stability)."""
    return BASE_SMOOTHING_VELOCITY_RAD_S * max(1.0, float(friction_scale) / 1.5)


def knob_trials(base, knobs: Knobs, seeds):
    """Stacked TrialParameters of `seeds` drawn under `base` with the knobs applied.

    Every effect is drawn from its own stream of the seed (exo_sim.realism.draw_trial), so
    a knob changes only its own draws: trial i keeps its bottle, disturbance frequencies
    and phases, and the same uniform numbers scaled, across settings.
    """
    from exo_bringup.experiments.offline import trial_parameters

    config = base.calibrated(
        disturbance_scale=knobs.disturbance_scale,
        actuator_gain_error=knobs.actuator_gain_error,
        human_perturbation=knobs.human_perturbation,
        payload_mass_range_kg=knobs.payload_mass_range_kg,
    )
    if knobs.drink_loss_range_kg is not None:
        loss = tuple(float(v) for v in knobs.drink_loss_range_kg)
        config = replace(config, payload=replace(config.payload, drink_loss_range_kg=loss))
    tp = trial_parameters(config, seeds)
    return replace(
        tp,
        friction_coulomb_nm=tp.friction_coulomb_nm * knobs.friction_scale,
        friction_viscous_nm_s_rad=tp.friction_viscous_nm_s_rad * knobs.friction_scale,
        payload_full_kg=tp.payload_full_kg * knobs.payload_scale,
        payload_drink_rate_kg_s=tp.payload_drink_rate_kg_s * knobs.payload_scale,
    )


def pd_row_statistics(rmse) -> dict:
    """{joint: rmse_statistics} of a (trials, 3) RMSE array."""
    rmse = np.asarray(rmse, dtype=float)
    return {joint: rmse_statistics(rmse[:, j]) for j, joint in enumerate(ACTUATED_JOINTS)}


def fit_loss(stats: dict) -> float:
    """Mean over joints 1, 3, 4 and (min, max, mean) of ln(sim / paper)^2."""
    terms = [math.log(stats[j][k] / TARGET[j][k]) ** 2 for j in ACTUATED_JOINTS for k in ("min", "max", "mean")]
    return float(np.mean(terms))


def fit_factor(loss: float) -> float:
    """exp(sqrt(loss)): the typical factor between simulated and paper numbers."""
    return float(math.exp(math.sqrt(loss)))


def evaluate_knobs(settings, seeds, time_scale=1.0, base=None, model=None, gains=None, progress=None) -> list:
    """PD + full compensation for every setting x seed in ONE batch; a dict per setting.

    base / model default to the pre-calibration baseline (baseline_uncertainty,
    baseline_model); the knobs are applied relative to them.

    Returns [{"knobs": asdict, "label", "stats": {joint: ...}, "loss", "fit_factor",
    "rmse": (trials, 3) list}] in the order of `settings`.
    """
    from exo_bringup.experiments.offline import run_task_offline
    from exo_control.gains import load_gains
    from exo_sim.realism import stack_trials

    settings = list(settings)
    seeds = tuple(int(s) for s in seeds)
    base = base if base is not None else baseline_uncertainty()
    model = model if model is not None else baseline_model()
    gains = gains if gains is not None else load_gains()
    fmax = max(k.friction_scale for k in settings)
    sim_unc = replace(base, friction=replace(base.friction, smoothing_velocity_rad_s=smoothing_velocity(fmax)))
    parts = [knob_trials(base, k, seeds) for k in settings]
    trials = stack_trials([type(p)(**{f: getattr(p, f)[i] for f in vars(p)}) for p in parts for i in range(len(seeds))])
    scale = [np.broadcast_to(np.asarray(k.command_gain_scale, dtype=float), (3,)) for k in settings]
    k1 = np.concatenate([np.tile(np.asarray(gains.k1) * c, (len(seeds), 1)) for c in scale])
    k2 = np.concatenate([np.tile(np.asarray(gains.k2) * c, (len(seeds), 1)) for c in scale])
    result = run_task_offline(
        "drinking",
        controller="pd",
        gravity="full",
        seeds=seeds * len(settings),
        time_scale=time_scale,
        uncertainty=sim_unc,
        model=model,
        gains=gains,
        record=("error",),
        trial_gains={"k1": k1, "k2": k2},
        trials=trials,
        progress=progress,
    )
    rmse = result.rmse()
    out = []
    for i, knobs in enumerate(settings):
        block = rmse[i * len(seeds) : (i + 1) * len(seeds)]
        stats = pd_row_statistics(block)
        loss = fit_loss(stats)
        out.append(
            {
                "knobs": asdict(knobs),
                "label": knobs.label(),
                "stats": stats,
                "loss": loss,
                "fit_factor": fit_factor(loss),
                "rmse": block.tolist(),
                "smoothing_velocity_rad_s": sim_unc.friction.smoothing_velocity_rad_s,
            }
        )
    return out


def decomposition_settings() -> list:
    """Each per-trial effect alone (others off), all off, all on (the defaults)."""
    off = Knobs(
        friction_scale=0.0,
        disturbance_scale=0.0,
        human_perturbation=0.0,
        actuator_gain_error=0.0,
        payload_scale=0.0,
        name="none (encoder, delay, armature, tracking only)",
    )
    return [
        off,
        replace(off, payload_scale=1.0, name="bottle only"),
        replace(off, human_perturbation=None, name="human-arm model error only"),
        replace(off, friction_scale=1.0, name="friction only"),
        replace(off, actuator_gain_error=None, name="actuator gain error only"),
        replace(off, disturbance_scale=1.0, name="disturbance only"),
        Knobs(name="all (sim.yaml defaults)"),
    ]


#: Stage 2 grids (log-spaced factors; human perturbation as a fraction < 1).
SCAN_GRID = {
    "command_gain_scale": (0.1, 0.15, 0.2, 0.3, 0.5),
    "friction_scale": (3.0, 6.0, 10.0, 15.0, 20.0),
    "disturbance_scale": (4.0, 8.0, 12.0, 16.0, 24.0),
    "human_perturbation": (0.3, 0.5, 0.7, 0.9),
}


def scan_settings(grid=None) -> list:
    grid = SCAN_GRID if grid is None else grid
    return [Knobs(**{name: value}) for name, values in grid.items() for value in values]


def best_per_knob(results) -> dict:
    """{knob: best result of the 1-D scan over it} (smallest loss)."""
    best: dict = {}
    for r in results:
        changed = [n for n in KNOB_NAMES if r["knobs"][n] != Knobs.__dataclass_fields__[n].default]
        if len(changed) != 1:
            continue
        name = changed[0]
        if name not in best or r["loss"] < best[name]["loss"]:
            best[name] = r
    return best


def _print_results(title, results, stream=sys.stdout) -> None:
    stream.write(f"\n{title}\n")
    head = "".join(f"{'j' + str(n) + ' mean':>10}{'range':>8}" for n in (1, 3, 4))
    stream.write(f"{'setting':<58}{head}{'fit x':>8}\n")
    for r in results:
        cells = "".join(f"{r['stats'][j]['mean']:10.4f}{r['stats'][j]['range']:8.4f}" for j in ACTUATED_JOINTS)
        stream.write(f"{r['label'][:57]:<58}{cells}{r['fit_factor']:8.2f}\n")
    p = "".join(f"{TARGET[j]['mean']:10.4f}{TARGET[j]['max'] - TARGET[j]['min']:8.4f}" for j in ACTUATED_JOINTS)
    stream.write(f"{'paper (Table III, PD + full)':<58}{p}\n")


#: Stage 3 grid, chosen from the scans (the command gain alone fits best, near 0.15; the
#: ranges are too wide, so the two payload readings and a little more disturbance are tried).
REFINE_GRID = {
    "payload": tuple(PAYLOAD_READINGS),
    "command_gain_scale": (0.12, 0.15, 0.18, 0.22),
    "disturbance_scale": (1.0, 2.0),
}
#: Stage 3b grid, chosen from stage 3: the bottle reading hardly changes the spread, which
#: at a low command gain comes from the per-trial human-arm and actuator-gain errors. In
#: the paper the 12 trials are one user on one robot, so those errors are mostly the same
#: in every trial (a systematic error the sim does not draw); per trial only a small part
#: varies (strap placement, motor temperature): +-5 % human, +-3 % gain.
REFINE_SPREAD_GRID = {
    "payload": ("within_trial",),
    "command_gain_scale": (0.12, 0.15, 0.18, 0.22),
    "disturbance_scale": (1.0, 2.0, 3.0),
    "spread": ((0.05, 0.03),),
}


def refine_settings(grid=None) -> list:
    """Knobs of a refine grid: payload reading x command gain x disturbance (x spread)."""
    import itertools

    grid = REFINE_GRID if grid is None else grid
    spreads = grid.get("spread", (None,))
    out = []
    for reading, c, d, spread in itertools.product(
        grid["payload"], grid["command_gain_scale"], grid["disturbance_scale"], spreads
    ):
        extra = dict(PAYLOAD_READINGS[reading])
        name = f"{reading} bottle, G x {c:g}, dist x {d:g}"
        if spread is not None:
            extra.update(human_perturbation=spread[0], actuator_gain_error=spread[1])
            name += f", human +-{spread[0]:g}, gain +-{spread[1]:g}"
        out.append(Knobs(command_gain_scale=c, disturbance_scale=d, name=name, **extra))
    return out


def per_joint_gain_scale(results, paper=TARGET) -> tuple:
    """Per-joint command gain factors hitting each joint's paper mean, from a G scan.

    results: evaluations that differ only in a uniform command_gain_scale; per joint,
    ln(mean RMSE) is interpolated linearly in ln(scale) between the two scan points that
    bracket the paper's mean (or extrapolated from the nearest two).
    """
    pts = sorted((float(r["knobs"]["command_gain_scale"]), r) for r in results)
    scales = np.log([c for c, _ in pts])
    out = []
    for joint in ACTUATED_JOINTS:
        means = np.log([r["stats"][joint]["mean"] for _, r in pts])
        target = math.log(paper[joint]["mean"])
        # RMSE falls as the gain grows: find the bracketing pair (means decreasing in scale).
        i = int(np.clip(np.searchsorted(-means, -target) - 1, 0, len(pts) - 2))
        w = (target - means[i]) / (means[i + 1] - means[i])
        out.append(float(np.exp(scales[i] + w * (scales[i + 1] - scales[i]))))
    return tuple(out)


def markdown_table(results) -> str:
    """A stage's results as a markdown table (mean and range per joint, fit factor)."""
    head = "| setting | j1 mean | j1 range | j3 mean | j3 range | j4 mean | j4 range | fit factor |"
    rows = [head, "|---|---|---|---|---|---|---|---|"]
    for r in results:
        cells = " | ".join(f"{r['stats'][j]['mean']:.4f} | {r['stats'][j]['range']:.4f}" for j in ACTUATED_JOINTS)
        rows.append(f"| {r['label']} | {cells} | {r['fit_factor']:.2f} |")
    paper = " | ".join(f"{TARGET[j]['mean']:.4f} | {TARGET[j]['max'] - TARGET[j]['min']:.4f}" for j in ACTUATED_JOINTS)
    rows.append(f"| **paper, PD + full** | {paper} | 1 |")
    return "\n".join(rows)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m exo_bringup.experiments.calibration", description=__doc__.splitlines()[0]
    )
    p.add_argument("--out", required=True, help="output folder (calibration.json)")
    p.add_argument("--stage", default="all", choices=["all", *STAGES])
    p.add_argument("--trials", type=int, default=12)
    p.add_argument("--seed-base", type=int, default=0)
    p.add_argument("--time-scale", type=float, default=1.0)
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--markdown", action="store_true", help="print calibration.json's stages as markdown tables")
    return p


STAGES = ("decompose", "scan", "refine", "refine_spread", "per_joint", "validate")


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "calibration.json"
    doc = json.loads(path.read_text()) if path.exists() else {}
    if args.markdown:
        for stage in STAGES:
            if stage in doc:
                print(f"\n### {stage}\n\n{markdown_table(doc[stage]['results'])}")
        return 0
    seeds = tuple(args.seed_base + i for i in range(args.trials))
    doc["target"] = TARGET
    doc["seeds"] = list(seeds)
    doc["time_scale"] = args.time_scale
    stages = STAGES if args.stage == "all" else (args.stage,)
    for stage in stages:
        wall = time.perf_counter()
        bar = None if args.quiet else ProgressBar(f"calibration {stage}")
        extra = {}
        if stage == "decompose":
            results = evaluate_knobs(decomposition_settings(), seeds, args.time_scale, progress=bar)
            _print_results("decomposition (PD + full compensation; each effect alone)", results)
        elif stage == "scan":
            results = evaluate_knobs(scan_settings(), seeds, args.time_scale, progress=bar)
            _print_results("one-knob scans", results)
            extra["best_per_knob"] = {k: v["label"] for k, v in best_per_knob(results).items()}
        elif stage in ("refine", "refine_spread"):
            grid = REFINE_GRID if stage == "refine" else REFINE_SPREAD_GRID
            results = evaluate_knobs(refine_settings(grid), seeds, args.time_scale, progress=bar)
            _print_results(f"{stage} grid", results)
            best = min(results, key=lambda r: r["loss"])
            extra["best"] = best["label"]
            extra["grid"] = {k: list(v) for k, v in grid.items()}
        elif stage == "per_joint":
            refine = doc.get("refine", {}).get("results", []) + doc.get("refine_spread", {}).get("results", [])
            if not refine:
                raise SystemExit("per_joint needs the refine stages' results in calibration.json")
            best = min(refine, key=lambda r: r["loss"])
            same = [
                r
                for r in refine
                if all(r["knobs"][k] == best["knobs"][k] for k in KNOB_NAMES if k != "command_gain_scale")
            ]
            scales = per_joint_gain_scale(same)
            knobs = {k: v for k, v in best["knobs"].items() if k not in ("command_gain_scale", "name")}
            knobs = {k: tuple(v) if isinstance(v, list) else v for k, v in knobs.items()}
            setting = Knobs(command_gain_scale=scales, name="per-joint G, " + best["label"].split(", G")[0], **knobs)
            results = evaluate_knobs([setting], seeds, args.time_scale, progress=bar)
            _print_results("per-joint command gain", results)
            extra["command_gain_scale"] = dict(zip(ACTUATED_JOINTS, scales, strict=True))
            extra["from"] = best["label"]
        else:
            from exo_bringup.experiments.table3 import run_table3

            res = run_table3(args.trials, args.seed_base, args.time_scale, ("pd_full_gc",), progress=bar)
            stats = res.statistics()["pd_full_gc"]
            loss = fit_loss(stats)
            results = [
                {
                    "label": "configuration files as they are (table3 path)",
                    "stats": stats,
                    "loss": loss,
                    "fit_factor": fit_factor(loss),
                    "rmse": res.rmse["pd_full_gc"].tolist(),
                    "command_gain_nm_per_unit": res.settings["command_gain_nm_per_unit"],
                }
            ]
            _print_results("validation", results)
        doc[stage] = {"results": results, "wall_time_s": time.perf_counter() - wall, **extra}
        path.write_text(json.dumps(doc, indent=2) + "\n")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
