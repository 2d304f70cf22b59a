"""The prediction tests of `tnctl evaluate` as one run: a model folder and a dataset folder in, the metrics
(with the model's and the data's identity) and the traces the figures draw out."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from tnctl.learning.data import Dataset
from tnctl.learning.evaluation import SHIPPED_MODEL_BOUNDS, EvalConfig, Trace, evaluate, traces
from tnctl.models.checkpoint import CONFIG_FILE, check_mechanism, load_any, no_shipped_model, shipped_model


@dataclass(frozen=True)
class PredictionSettings:
    """One evaluation: the model folder, the dataset folder, and how it is measured.

    Attributes:
        data: dataset folder (from `tnctl collect`; a seed the model was not trained on).
        model: model folder (None: the shipped model of the dataset's mechanism, `tnctl.models.checkpoint.shipped_model`).
        stride: steps between window starts.
        long_seconds: the long free-fall prediction, s.
        split: validate on what follows the first `split` seconds instead of the dataset's split (None: its own).
    """

    data: str
    model: str | None = None
    stride: int = EvalConfig().stride
    long_seconds: float = EvalConfig().long_seconds
    split: float | None = None

    def eval_config(self) -> EvalConfig:
        return EvalConfig(stride=self.stride, long_seconds=self.long_seconds)


@dataclass
class PredictionResult:
    """The metrics (`tnctl evaluate --json`), the traces of the figures, and the data's step."""

    metrics: dict
    traces: list[Trace]
    dt: float
    settings: PredictionSettings
    joints: tuple[str, ...] = ()


def run_prediction(settings: PredictionSettings) -> PredictionResult:
    """Load the model and the data (one-line errors), run both tests, identify what was measured. Without a model,
    the shipped one of the dataset's mechanism."""
    if settings.model is None:
        ds = Dataset.load(settings.data)
        name = str(ds.mechanism["name"])
        path = shipped_model(name)
        if not (path / CONFIG_FILE).is_file():
            raise no_shipped_model(name, name, None, given="the dataset's mechanism")
        model_path = str(path)
        model, config = load_any(model_path)
    else:
        model_path = str(settings.model)
        model, config = load_any(model_path)
        ds = Dataset.load(settings.data, n_dof=config["n_dof"])
    check_mechanism(config, ds.mechanism, f"model {model_path}")  # the data's mechanism: same joints and actuators
    if settings.split is not None:
        ds = ds.with_split(settings.split, "--split")
    cfg = settings.eval_config()
    result = evaluate(model, ds, cfg)
    trained_on = config.get("data", {}).get("arrays_sha256")
    result = {
        **result,
        "model": {"path": model_path, "arch": config["arch"], "config": config["model_config"], "weights_sha256": config["weights_sha256"]},
        "data": {"path": str(settings.data), "arrays_sha256": ds.hash(), "seed": ds.meta.get("seed"), "split": ds.meta["split"]},
        "config": config["model_config"],
        "trained_on_this_data": trained_on == ds.hash(),
        "bounds": SHIPPED_MODEL_BOUNDS,
    }
    return PredictionResult(result, traces(model, ds, cfg), ds.dt, settings, tuple(ds.mechanism["joints"]))


def write_outputs(
    result: PredictionResult, *, json: str | Path | None = None, rrd: str | Path | None = None, plots: str | Path | None = None
) -> None:
    """The run's JSON, recording and figures (whichever are asked for)."""
    from tnctl.sim.io import atomic_write_json
    from tnctl.viz.prediction import write_plots, write_recording

    if json:
        atomic_write_json(json, result.metrics)
    if plots:
        write_plots(Path(plots), result.traces, result.metrics, dt=result.dt, joints=result.joints or None)
    if rrd:
        write_recording(rrd, result.traces, joints=result.joints or None, properties=_properties(result))


def _properties(run: PredictionResult) -> dict:
    """The recording properties of an evaluation: its options, model (path, weights hash), data (path, arrays hash), headline metrics."""
    from tnctl.viz.recording import run_properties

    result, s = run.metrics, run.settings
    settings = {"stride": s.stride, "long_seconds": s.long_seconds, "split": s.split}
    outcome = {k: result[k] for k in SHIPPED_MODEL_BOUNDS if k in result}
    model = {k: result["model"][k] for k in ("path", "arch", "weights_sha256")}
    return run_properties("evaluate", settings, model=model, data=result["data"], outcome=outcome)
