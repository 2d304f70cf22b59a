"""The paper's experiments end to end, from the shipped model: `tnctl experiment paper --out DIR`.

Each experiment is the settings of one `tnctl` command's run; it runs through the same library
functions the command calls and writes what the command writes (JSON, recording, figures) under
`DIR/<name>/`, and its section of `DIR/metrics.json` records the command line that reproduces it from
the shell. `DIR/report.md` puts each of the paper's claims next to what was measured here.

Kept as one module: the experiment lists, their runner and the report read and write the same metrics.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypedDict

from tnctl.experiments.closed_loop import run_control
from tnctl.experiments.closed_loop import write_outputs as write_control
from tnctl.experiments.control_settings import ControlSettings
from tnctl.experiments.estimation import EstimationSettings, run_estimation
from tnctl.experiments.estimation import write_outputs as write_estimation
from tnctl.experiments.prediction import PredictionSettings, run_prediction
from tnctl.experiments.prediction import write_outputs as write_prediction
from tnctl.learning.collect_config import CollectConfig
from tnctl.learning.collection import collect
from tnctl.sim.errors import ConfigError
from tnctl.sim.io import atomic_write_json, atomic_write_text
from tnctl.sim.model import PlantSpec, build
from tnctl.threads import torch_threads
from tnctl.viz.control import plot_comparison, plot_control

if TYPE_CHECKING:
    from tnctl.viz.live import LiveStream

    #: Opens the live stream of one run, named after it (None: none this time).
    LiveStreams = Callable[[str], LiveStream | None]

#: The paper's tracking target (theta1, theta2), rad, held at rest.
TRACK_TARGET = (0.7, -1.4)


@dataclass(frozen=True)
class DatasetRun:
    """`tnctl collect` of a validation dataset: what it simulates and its seed (nominal plant)."""

    config: CollectConfig
    seed: int


Settings = DatasetRun | PredictionSettings | EstimationSettings | ControlSettings
#: The command each kind of experiment is, and the output options it takes.
COMMAND = {DatasetRun: "collect", PredictionSettings: "evaluate", EstimationSettings: "estimate", ControlSettings: "control"}


@dataclass(frozen=True)
class Experiment:
    """One experiment: the settings of one `tnctl` command's run, and what it shows.

    Attributes:
        name: section of metrics.json and folder name.
        settings: what runs (the command follows from the type: `COMMAND`).
        title: one line for the report.
    """

    name: str
    settings: Settings
    title: str

    @property
    def command(self) -> str:
        return COMMAND[type(self.settings)]


class _Tracking(TypedDict):
    """What the tracking experiments change in the regulation ones."""

    plant: PlantSpec
    target: tuple[float, float]
    duration: float


class _ShortEpisodes(TypedDict, total=False):
    """The quick dataset's shorter episodes (nothing: the defaults)."""

    duration: float
    train_seconds: float


def experiments(quick: bool = False, seed: int = 0) -> list[Experiment]:
    """The paper's experiments; `quick` shortens every one of them (the test suite's version)."""
    reg = 2.5 if quick else 10.0  # regulation episodes: equal lengths, so costs compare
    track = 3.0 if quick else 15.0
    switch = (4.0, 2.0) if quick else (15.0, 5.0)
    counts = (4, 4, 2) if quick else (16, 16, 8)
    short: _ShortEpisodes = {"duration": 4.0, "train_seconds": 2.0} if quick else {}
    data = CollectConfig(n_open_loop=counts[0], n_lqr=counts[1], n_lqr_target=counts[2], **short)
    changed, heavy = PlantSpec("changed"), PlantSpec("heavy")
    fixed = ControlSettings(estimator="ukf", seed=seed)
    adaptive = ControlSettings(estimator="jukf", seed=seed)
    tracking: _Tracking = {"plant": changed, "target": TRACK_TARGET, "duration": track}
    est_duration = 3.0 if quick else 5.0
    transient = EstimationSettings(
        scenario="free-fall", init=(1.0, -1.0, 0.0, 0.0), init_estimate="zero", p0_theta=0.5, p0_omega=10.0, skip=0.0,
        duration=est_duration, seed=seed,
    )  # fmt: skip
    return [
        Experiment("dataset", DatasetRun(data, 10_000 + seed), "validation data from an unseen seed"),
        Experiment("prediction", PredictionSettings(data="dataset"), "free-fall and closed-loop predictions (paper figs. 3-4)"),
        Experiment("estimation", EstimationSettings(duration=est_duration, seed=seed), "EKF vs UKF (paper fig. 5)"),
        Experiment("estimation_transient", transient, "EKF vs UKF converging from 1 rad off (P0 to match), RMSE over the whole episode"),
        Experiment("nominal", replace(fixed, duration=reg), "TN-MPC + UKF on the nominal plant (paper fig. 6)"),
        Experiment("changed_fixed", replace(fixed, plant=changed, duration=reg), "changed plant, no adaptation (paper fig. 8)"),
        Experiment("changed_adaptive", replace(adaptive, plant=changed, duration=reg), "changed plant, jUKF (paper fig. 9)"),
        Experiment("heavy_fixed", replace(fixed, plant=heavy, duration=reg), "c1 0.01, m2 0.5 kg, no adaptation"),
        Experiment("heavy_adaptive", replace(adaptive, plant=heavy, duration=reg), "c1 0.01, m2 0.5 kg, jUKF adaptation"),
        Experiment("nominal_adaptive", replace(adaptive, duration=reg), "nominal plant with adaptation on (must not degrade)"),
        Experiment("tracking_fixed", replace(fixed, **tracking), "tracking 0.7/-1.4, changed plant, no adaptation (paper fig. 10)"),
        Experiment("tracking_adaptive", replace(adaptive, **tracking), "tracking 0.7/-1.4, changed plant, jUKF (paper fig. 11)"),
        Experiment(
            "switch_adaptive",
            replace(adaptive, duration=switch[0], plant=PlantSpec(switches=((switch[1], "changed", ()),))),
            "plant switches to the changed one mid-episode, adaptation on",
        ),
    ]


@dataclass(frozen=True)
class Comparison:
    """One figure that overlays runs the paper compares, on shared axes.

    Attributes:
        file: the PNG in the output folder (a PDF beside it).
        runs: experiment names, drawn in this order.
        title: what is compared (the scenario is added from the runs' settings).
    """

    file: str
    runs: tuple[str, ...]
    title: str


#: The paper's fixed-vs-adaptive comparisons; `run_experiments` writes each whose runs it ran.
COMPARISONS: tuple[Comparison, ...] = (
    Comparison("comparison.png", ("fixed", "adaptive"), "fixed vs adaptive TN-MPC"),
    Comparison("comparison_changed.png", ("changed_fixed", "changed_adaptive"), "changed plant, regulation: fixed vs adaptive"),
    Comparison("comparison_heavy.png", ("heavy_fixed", "heavy_adaptive"), "heavier change, regulation: fixed vs adaptive"),
    Comparison("comparison_tracking.png", ("tracking_fixed", "tracking_adaptive"), "tracking: fixed vs adaptive"),
)


#: The demo's swing-up runs at least this long, s: the acrobot is in the band at 3.2 s and must stay for the last second.
SWINGUP_DEMO_MIN_S = 6.0


def demo_experiments(seed: int = 0, duration: float = 10.0) -> list[Experiment]:
    """The main job (`make demo`): tracking 0.7/-1.4 on the changed plant, fixed model vs adaptation; and the acrobot
    swung up from hanging on its identified model with the UKF from positions."""
    base = ControlSettings(seed=seed, plant=PlantSpec("changed"), target=TRACK_TARGET, duration=duration)
    swing = ControlSettings(seed=seed, plant=PlantSpec(mechanism="acrobot"), task="swingup", duration=max(duration, SWINGUP_DEMO_MIN_S))
    return [
        Experiment("fixed", replace(base, estimator="ukf"), "changed plant, target 0.7/-1.4: fixed TN-MPC + UKF"),
        Experiment("adaptive", replace(base, estimator="jukf"), "changed plant, target 0.7/-1.4: adaptive TN-MPC + jUKF"),
        Experiment("swingup", swing, "the acrobot from hanging: swing-up on its identified model + UKF, then the MPC holds it"),
    ]


def run_one(exp: Experiment, folder: Path, dataset: Path, live: LiveStreams | None = None) -> dict[str, Any] | None:
    """Run one experiment through the library, writing what its command would write; its metrics (None: the dataset).

    `live(name)` opens a live stream for a closed-loop or estimation run (`tnctl.viz.live`; None from it: none this
    time); the run streams into it as it goes, and it is closed after the run's files are written."""
    s = exp.settings
    if isinstance(s, DatasetRun):
        collect(build(PlantSpec()), s.config, s.seed).save(dataset, overwrite=True)
        return None
    folder.mkdir(parents=True, exist_ok=True)
    if isinstance(s, PredictionSettings):
        pred = run_prediction(replace(s, data=str(dataset)))
        write_prediction(pred, json=folder / "metrics.json", rrd=folder / f"{exp.name}.rrd", plots=folder)
        return pred.metrics
    stream = live(exp.name) if live is not None else None
    try:
        if isinstance(s, EstimationSettings):
            est = run_estimation(s, live=stream)
            write_estimation(est, json=folder / "metrics.json", rrd=folder / f"{exp.name}.rrd", plots=folder, live=stream)
            return est.metrics
        ctl = run_control(s, live=stream)
        write_control(ctl, npz=folder / f"{exp.name}.npz", rrd=folder / f"{exp.name}.rrd", json=folder / "metrics.json", live=stream)
    finally:
        note = stream.close() if stream is not None else None
        if note:
            print(f"tnctl: {note}; the files written are complete", file=sys.stderr)
    plot_control(folder / f"{exp.name}.npz", folder / f"{exp.name}.png", exp.title, metrics=ctl.metrics, name=exp.name)
    return ctl.metrics


#: The command line that reproduces an experiment, its outputs in a folder, given the dataset's folder
#: (`tnctl.cli.argv.experiment_argv`: the options are the CLI's).
CommandOf = Callable[[Experiment, Path, Path], list[str]]


def run_experiments(
    exps: list[Experiment], out: Path, log: Callable[[str], None] = print, live: LiveStreams | None = None,
    command_of: CommandOf | None = None,
) -> dict[str, Any]:  # fmt: skip
    """Run `exps` in order into `out/<name>/`; returns their metrics by name (plus `timings_s`), each with the
    `tnctl` command that reproduces it when `command_of` gives it (`tnctl experiment` does). `live`: see `run_one`."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"the output folder {str(out)!r} is a file")
    out.mkdir(parents=True, exist_ok=True)
    dataset = out / "dataset"
    metrics: dict[str, Any] = {}
    timings: dict[str, float] = {}
    with torch_threads():  # as the commands do: small tensors gain nothing from threads
        for exp in exps:
            folder = out / exp.name
            command = "tnctl " + " ".join(command_of(exp, folder, dataset)) if command_of is not None else None
            log(f"[{exp.name}] ({len(timings) + 1}/{len(exps)}) {exp.title}")
            if command is not None:
                log(f"  {command}")
            t0 = time.perf_counter()
            section = run_one(exp, folder, dataset, live)
            timings[exp.name] = time.perf_counter() - t0
            if section is not None:
                metrics[exp.name] = {**section, **({"command": command} if command is not None else {})}
    for comp in COMPARISONS:
        if all(name in metrics and (out / name / f"{name}.npz").exists() for name in comp.runs):
            runs = [(name, out / name / f"{name}.npz", metrics[name]) for name in comp.runs]
            plot_comparison(runs, out / comp.file, comp.title)
            log(f"[figure] {out / comp.file} (and .pdf): {', '.join(comp.runs)}")
    metrics["timings_s"] = timings
    return metrics


def figure_files(exps: list[Experiment]) -> tuple[str, ...]:
    """The PNG figures (each with a PDF beside it, `tnctl.viz.figures.FORMATS`) that `run_experiments(exps, DIR)`
    writes, relative to DIR: each command's own, each control run's, the comparisons of `COMPARISONS`."""
    from tnctl.viz.estimation import PLOT_FILES as ESTIMATE_PLOTS
    from tnctl.viz.prediction import PLOTS as EVALUATE_PLOTS

    out: list[str] = []
    for exp in exps:
        if exp.command in ("evaluate", "estimate"):
            out += [f"{exp.name}/{f}" for f in (EVALUATE_PLOTS if exp.command == "evaluate" else ESTIMATE_PLOTS)]
        if exp.command == "control":
            out.append(f"{exp.name}/{exp.name}.png")
    names = {exp.name for exp in exps if exp.command == "control"}
    out += [c.file for c in COMPARISONS if set(c.runs) <= names]
    return tuple(out)


#: The figures of `tnctl experiment demo` and `tnctl experiment paper` (PNG, a PDF beside each), relative to --out.
DEMO_FIGURES = figure_files(demo_experiments())
PAPER_FIGURES = figure_files(experiments())


def run_paper(
    out: Path, quick: bool = False, seed: int = 0, log: Callable[[str], None] = print, live: LiveStreams | None = None,
    command_of: CommandOf | None = None,
) -> dict[str, Any]:  # fmt: skip
    """Every experiment of the paper into `out`, then `out/metrics.json` and `out/report.md` (`live`: see `run_one`;
    `command_of`: `run_experiments`)."""
    metrics = run_experiments(experiments(quick, seed), out, log, live, command_of)
    metrics["quick"] = quick
    atomic_write_json(Path(out) / "metrics.json", metrics)
    atomic_write_text(Path(out) / "report.md", report(metrics))
    return metrics


def run_demo(
    out: Path, seed: int = 0, log: Callable[[str], None] = print, duration: float = 10.0, live: LiveStreams | None = None,
    command_of: CommandOf | None = None,
) -> tuple[dict[str, Any], str]:  # fmt: skip
    """The main job; returns the metrics and the comparison table it prints (`live`, `command_of`: `run_experiments`)."""
    metrics = run_experiments(demo_experiments(seed, duration), out, log, live, command_of)
    atomic_write_json(Path(out) / "metrics.json", metrics)
    lines = [
        "changed plant (shoulder damping 0.01, link 2 mass 0.3 kg), "
        f"from theta1=0.1, theta2=-0.1 to theta1=0.7, theta2=-1.4, {duration:g} s:",
        f"{'':26}{'success':>8}{'offset theta1':>15}{'offset theta2':>15}{'cost':>10}{'step ms':>9}",
    ]
    for name, label in (("fixed", "fixed TN-MPC (UKF)"), ("adaptive", "adaptive TN-MPC (jUKF)")):
        m = metrics[name]
        off = m["steady_offset"]
        cost = "n/a" if m["cost"] is None else f"{m['cost']:.2f}"  # a diverged run has no cost
        lines.append(
            f"{label:26}{_fmt(m['success']):>8}{off['shoulder']:>+15.4f}{off['elbow']:>+15.4f}{cost:>10}{m['step_ms_median']:>9.2f}"
        )
    sw, plan = metrics["swingup"], metrics["swingup"]["swingup"]
    band = "never" if plan["swingup_time_s"] is None else f"{plan['swingup_time_s']:.2f} s"
    lines.append(
        f"acrobot swung up from hanging (identified model + UKF): success {_fmt(sw['success'])}, in the band first at {band} "
        f"(plan {plan['plan_s']:g} s, planned in {plan['planning_wall_s']:.1f} s)"
    )
    lines.append("recordings: " + "  ".join(f"rerun {Path(out) / n / (n + '.rrd')}" for n in ("fixed", "adaptive", "swingup")))
    lines.append(f"figure: {Path(out) / 'comparison.pdf'} (and .png): both runs on the same axes")
    return metrics, "\n".join(lines)


def _fmt(v: Any, digits: int = 4, none: str = "n/a") -> str:
    if v is None:
        return none
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.{digits}g}"
    return str(v)


def claims(m: dict[str, Any]) -> list[tuple[str, str, bool | None]]:
    """(paper claim, what was measured, does it hold here)."""
    out: list[tuple[str, str, bool | None]] = []
    p = m["prediction"]
    ff, cl5, cl50 = p.get("free_fall_final_error"), p.get("closed_loop_rmse_5"), p.get("closed_loop_rmse_50")
    out.append(
        (
            "TN free-fall predictions are long-term accurate and converge to the stable equilibrium (theta1 = pi, theta2 = 0)",
            f"free_fall_rmse_100 = {_fmt(p.get('free_fall_rmse_100'))} rad; last-second distance from hanging = {_fmt(ff)} rad",
            ff is not None and ff <= 0.05,
        )
    )
    out.append(
        (
            "Near upright under LQR, TN predictions are accurate for about 0.5 s (50 steps)",
            f"closed_loop_rmse_5 = {_fmt(cl5)} rad, closed_loop_rmse_50 = {_fmt(cl50)} rad",
            cl50 is not None and cl50 <= 0.01,
        )
    )
    e = m["estimation"]
    u, k = e["ukf"]["rmse_omega"], e["ekf"]["rmse_omega"]
    out.append(
        (
            "The UKF's state estimate is significantly better than the EKF's",
            f"rmse_omega UKF {_fmt(u)} vs EKF {_fmt(k)} rad/s (ratio {_fmt(k / u, 3)})",
            u < k,
        )
    )
    et = m["estimation_transient"]
    u, k = et["ukf"]["rmse_omega"], et["ekf"]["rmse_omega"]
    out.append(
        (
            "(ours) The same while converging: from angles 1 rad off (P0 to match), the UKF's integral RMSE over the whole "
            "episode is clearly lower (here: by at least 10%)",
            f"rmse_omega UKF {_fmt(u)} vs EKF {_fmt(k)} rad/s (ratio {_fmt(k / u, 3)})",
            u <= 0.9 * k,
        )
    )
    n = m["nominal"]
    out.append(
        (
            "TN-MPC with the UKF stabilises the pendulum from [0.1, 0, -0.1, 0]",
            f"success {_fmt(n['success'])}, settled in {_fmt(n['settle_time_s'])} s, cost {_fmt(n['cost'])}",
            bool(n["success"]),
        )
    )
    cf, ca = m["changed_fixed"], m["changed_adaptive"]
    out.append(
        (
            "On the changed plant (c1 0.1 -> 0.01, m2 0.2 -> 0.3 kg) the fixed-model MPC degrades",
            f"cost {_fmt(cf['cost'])} vs nominal {_fmt(n['cost'])} (ratio {_fmt(cf['cost'] / n['cost'], 3)}), "
            f"success {_fmt(cf['success'])}",
            # None: it copes with the paper's change here; the heavier change below shows the difference.
            True if (cf["cost"] > 1.2 * n["cost"] or not cf["success"]) else None,
        )
    )
    out.append(
        (
            "The jUKF adaptation recovers the performance (here: cost within 20% of the nominal fixed controller's)",
            f"cost {_fmt(ca['cost'])} (ratio to nominal {_fmt(ca['cost'] / n['cost'], 3)}; to the fixed MPC on the changed plant "
            f"{_fmt(ca['cost'] / cf['cost'], 3)}), success {_fmt(ca['success'])}",
            bool(ca["success"]) and ca["cost"] <= 1.2 * n["cost"],
        )
    )
    hf, ha = m["heavy_fixed"], m["heavy_adaptive"]
    out.append(
        (
            "(ours) A larger change (c1 0.01, m2 0.5 kg) that the fixed controller does not cope with, adaptation does",
            f"fixed: success {_fmt(hf['success'])}, cost {_fmt(hf['cost'])}; "
            f"adaptive: success {_fmt(ha['success'])}, cost {_fmt(ha['cost'])}",
            (not hf["success"]) and bool(ha["success"]),
        )
    )
    na = m["nominal_adaptive"]
    out.append(
        (
            "(ours) Adaptation on an unchanged plant costs at most 5% over the fixed model",
            f"cost {_fmt(na['cost'])} vs {_fmt(n['cost'])} (ratio {_fmt(na['cost'] / n['cost'], 3)})",
            na["cost"] <= 1.05 * n["cost"],
        )
    )
    tf, ta = m["tracking_fixed"], m["tracking_adaptive"]
    off_f = max(abs(v) for v in tf["steady_offset"].values())
    off_a = max(abs(v) for v in ta["steady_offset"].values())
    bias = tf["estimate_bias"]
    out.append(
        (
            "Without adaptation, a non-equilibrium target (0.7, -1.4) is tracked with an offset and a biased state estimate",
            f"offset {_fmt(off_f)} rad; estimate bias theta1 {_fmt(bias['shoulder'])}, theta2 {_fmt(bias['elbow'])} rad",
            off_f > 0.02,
        )
    )
    out.append(
        (
            "With adaptation the target is tracked with minimum offset (here: <= 0.02 rad on both angles)",
            f"offset {_fmt(off_a)} rad (theta1 {_fmt(ta['steady_offset']['shoulder'])}, theta2 {_fmt(ta['steady_offset']['elbow'])}); "
            f"estimate bias theta1 {_fmt(ta['estimate_bias']['shoulder'])}, theta2 {_fmt(ta['estimate_bias']['elbow'])} rad",
            bool(ta["success"]) and off_a <= 0.02,
        )
    )
    sw = m["switch_adaptive"]
    out.append(
        (
            "(ours) A mid-episode switch to the changed plant does not lose the pendulum with adaptation on",
            f"success {_fmt(sw['success'])}, final error theta1 {_fmt(sw['final_error']['shoulder'])}, "
            f"theta2 {_fmt(sw['final_error']['elbow'])} rad",
            bool(sw["success"]),
        )
    )
    return out


def report(m: dict[str, Any]) -> str:
    lines = [
        "# Tustin-Net adaptive MPC: the paper's claims, measured",
        "",
        "Written by `tnctl experiment paper`"
        + (" (quick, shortened episodes: numbers are not the reference ones)" if m.get("quick") else "")
        + ".",
        "Every number below is read from `metrics.json` in this folder; each section there records the command that produced it.",
        "",
        "| claim (paper) | measured here | holds |",
        "| --- | --- | --- |",
    ]
    for claim, measured, ok in claims(m):
        held = (
            "quick run, not the reference"
            if m.get("quick")
            else _fmt(ok, none="no: the fixed MPC copes with this change here (see the heavier one)")
        )
        lines.append(f"| {claim} | {measured} | {held} |")
    lines += [
        "",
        "## Runs",
        "",
        "| experiment | success | cost | settle time, s | final error, rad | step ms (median / p95) |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for name, sec in m.items():
        if isinstance(sec, dict) and "cost" in sec:
            fe = sec["final_error"]
            lines.append(
                f"| {name} | {_fmt(sec['success'])} | {_fmt(sec['cost'])} | {_fmt(sec['settle_time_s'])} | "
                f"{_fmt(fe['shoulder'])} / {_fmt(fe['elbow'])} | {_fmt(sec['step_ms_median'], 3)} / {_fmt(sec['step_ms_p95'], 3)} |"
            )
    lines += ["", "## Figures", "", "Each as PNG and PDF (same name), in this folder:", ""]
    lines += [f"- `{c.file[:-4]}.pdf`: {c.title} ({', '.join(c.runs)})" for c in COMPARISONS if all(r in m for r in c.runs)]
    lines += ["- `<experiment>/<experiment>.pdf`: each control run alone; `prediction/`, `estimation*/`: prediction and estimation"]
    lines += ["", f"Wall time per experiment (s): {', '.join(f'{k} {v:.1f}' for k, v in m['timings_s'].items())}.", ""]
    return "\n".join(lines)
