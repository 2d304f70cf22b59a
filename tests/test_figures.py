"""The figures: PNG and PDF of each, wrapped angles, set point, limits and switch markers, fixed vs adaptive on one axis."""

from pathlib import Path

import numpy as np
import pytest
from conftest import assert_pair, run_cli

import tnctl.viz.figures as figures
from tnctl.estimation.replay import EstimationTrace
from tnctl.experiments.paper import COMPARISONS, DEMO_FIGURES, PAPER_FIGURES
from tnctl.learning.evaluation import Trace as EvalTrace
from tnctl.viz import estimation as estimate
from tnctl.viz import prediction as evaluate
from tnctl.viz.control import plot_comparison, plot_control
from tnctl.viz.figures import figure_paths, save_figure, wrap, wrapped_line


@pytest.fixture
def drawn(monkeypatch):
    """The figures saved during the test (still inspectable after `save_figure` closed them)."""
    figs = {}
    original = figures.save_figure

    def keep(fig, path, dpi=110):
        figs[Path(path).name] = fig
        return original(fig, path, dpi)

    monkeypatch.setattr(figures, "save_figure", keep)
    return figs


def lines_with(ax, label_start: str) -> list:
    return [ln for ln in ax.get_lines() if str(ln.get_label()).startswith(label_start)]


def hlines(ax) -> list[float]:
    """y of the horizontal full-width lines (`axhline`) of an axis."""
    out = []
    for ln in ax.get_lines():
        x, y = np.asarray(ln.get_xdata(), float), np.asarray(ln.get_ydata(), float)
        if len(x) == 2 and tuple(x) == (0.0, 1.0) and y[0] == y[1]:
            out.append(float(y[0]))
    return out


def vlines(ax) -> list[float]:
    out = []
    for ln in ax.get_lines():
        x, y = np.asarray(ln.get_xdata(), float), np.asarray(ln.get_ydata(), float)
        if len(y) == 2 and tuple(y) == (0.0, 1.0) and x[0] == x[1]:
            out.append(float(x[0]))
    return out


def assert_wrapped(line, centre: float = 0.0) -> None:
    """Every plotted value within one turn around `centre`, and no stroke across the plot at a wrap."""
    y = np.asarray(line.get_ydata(), float)
    finite = y[np.isfinite(y)]
    assert len(finite) and finite.min() >= centre - np.pi - 1e-12 and finite.max() < centre + np.pi, line.get_label()
    steps = np.abs(np.diff(y))
    assert not np.any(steps[np.isfinite(steps)] > np.pi), line.get_label()


# -- the helpers ------------------------------------------------------------------------------------------
def test_wrap_and_the_wrapped_line_break_at_the_wrap():
    a = np.linspace(-7.0, 7.0, 1401)
    w = wrap(a)
    assert w.min() >= -np.pi and w.max() < np.pi and np.allclose(np.sin(w), np.sin(a))
    assert wrap(np.pi) == -np.pi and 0.0 <= wrap(-0.1, np.pi) - (2 * np.pi - 0.1) < 1e-12
    t, y = wrapped_line(np.arange(len(a)) * 0.01, a)
    assert np.isnan(y).sum() == 2  # -7 .. 7 rad wraps at -pi and at pi
    finite = np.isfinite(y)
    assert np.allclose(y[finite], w) and np.all(np.diff(t) > 0)


def test_save_figure_writes_png_and_pdf_or_neither(tmp_path, monkeypatch):
    plt = figures.pyplot()
    fig, ax = plt.subplots()
    ax.plot([0, 1], [0, 1])
    fig.tight_layout()
    draws: list[object] = []
    fig.canvas.mpl_connect("draw_event", draws.append)
    written = save_figure(fig, tmp_path / "a.png")
    assert written == [tmp_path / "a.png", tmp_path / "a.pdf"]
    # one draw per format: with the placeholder engine `tight_layout()` leaves, savefig would first draw it unrendered
    assert len(draws) == 2
    assert_pair(tmp_path / "a.png")
    first = (tmp_path / "a.pdf").read_bytes()
    fig, ax = plt.subplots()
    ax.plot([0, 1], [0, 1])
    fig.tight_layout()
    save_figure(fig, tmp_path / "b.png")
    assert (tmp_path / "b.pdf").read_bytes() == first  # no creation date: the same figure gives the same file

    fig, ax = plt.subplots()
    real = fig.savefig

    def fail_on_pdf(fname, **kw):
        if kw.get("format") == "pdf":
            raise OSError(28, "No space left on device")
        return real(fname, **kw)

    monkeypatch.setattr(fig, "savefig", fail_on_pdf)
    (tmp_path / "c.png").write_bytes(b"old")
    with pytest.raises(OSError, match="No space left"):
        save_figure(fig, tmp_path / "c.png")
    assert (tmp_path / "c.png").read_bytes() == b"old" and not (tmp_path / "c.pdf").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.pdf", "a.png", "b.pdf", "b.png", "c.png"]  # no temp left


def test_figure_lists_name_both_formats_and_the_comparisons():
    assert DEMO_FIGURES == ("fixed/fixed.png", "adaptive/adaptive.png", "swingup/swingup.png", "comparison.png")
    for name in ("comparison_changed.png", "comparison_heavy.png", "comparison_tracking.png", "prediction/rmse_by_step.png"):
        assert name in PAPER_FIGURES
    runs = {c.file: c.runs for c in COMPARISONS}
    assert runs["comparison_tracking.png"] == ("tracking_fixed", "tracking_adaptive")
    assert runs["comparison_changed.png"] == ("changed_fixed", "changed_adaptive")


# -- control figures -------------------------------------------------------------------------------------
def _control_run(folder: Path, name: str, offset: float, switch: bool = True) -> tuple[Path, dict]:
    """A synthetic control run (npz as `tnctl control --out` writes it, metrics as `--json`): a turn in theta1."""
    n = 300
    t = np.arange(n + 1) * 0.01
    x = np.zeros((n + 1, 4))
    x[:, 0] = 0.7 + offset + np.linspace(0.0, 2 * np.pi + 0.5, n + 1)  # goes once round: must wrap
    x[:, 1] = -1.4 - offset
    npz = folder / f"{name}.npz"
    np.savez(npz, time=t, true_state=x, measurement=x[:, :2], torque=np.full((n, 2), 0.3), estimate=x[:-1] + 0.01)
    metrics = {
        "success": offset == 0.0,
        "status": "ok",
        "settle_time_s": 1.2 if offset == 0.0 else None,
        "cost": 10.0 + offset,
        "steady_offset": {"shoulder": offset, "elbow": -offset},
        "duration_s": 3.0,
        "events": [{"time": 1.5, "event": "plant switched to changed"}] if switch else [],
        "settings": {
            "controller": "mpc",
            "estimator": "jukf" if offset == 0.0 else "ukf",
            "params": "changed",
            "sets": [],
            "plant_sets": [],
            "target": {"shoulder": 0.7, "elbow": -1.4},
            "switches": [[1.5, "changed", []]] if switch else [],
        },
    }
    if offset:
        metrics["failure_reason"] = f"steady offset {offset:g} rad"
    return npz, metrics


@pytest.mark.slow
def test_a_control_figure_has_the_set_point_limits_switch_and_settle_markers_and_wrapped_angles(tmp_path, drawn):
    npz, m = _control_run(tmp_path, "adaptive", 0.0)
    written = plot_control(npz, tmp_path / "adaptive.png", "changed plant, target 0.7/-1.4", metrics=m, name="adaptive")
    assert written == [tmp_path / "adaptive.png", tmp_path / "adaptive.pdf"]
    assert_pair(tmp_path / "adaptive.png")
    fig = drawn["adaptive.png"]
    angles, _, torques = fig.axes
    title = angles.get_title().replace("\n", " ")  # wrapped to the figure's width
    assert (
        title.startswith("adaptive: changed plant")
        and "target shoulder = 0.7, elbow = -1.4 rad" in title
        and "success, settled 1.20 s" in title
    )
    assert "switch at 1.5 s to changed" in title
    for label in ("shoulder", "elbow", "shoulder estimate", "elbow estimate"):
        (line,) = [ln for ln in angles.get_lines() if ln.get_label() == label]
        assert_wrapped(line)
    assert [ln.get_linestyle() for ln in lines_with(angles, "shoulder target")] == ["--"]
    assert sorted(hlines(angles)) == pytest.approx([-1.4, 0.7])
    assert sorted(hlines(torques)) == pytest.approx([-1.5, 1.5])  # the changed plant keeps the nominal limits
    for ax in fig.axes:
        assert sorted(vlines(ax)) == pytest.approx([1.2, 1.5])  # settled, switch


@pytest.mark.slow
def test_a_failed_run_says_why_in_its_title(tmp_path, drawn):
    npz, m = _control_run(tmp_path, "fixed", 0.1, switch=False)
    plot_control(npz, tmp_path / "fixed.png", "changed plant", metrics=m, name="fixed")
    angles = drawn["fixed.png"].axes[0]
    assert "FAILED: steady offset 0.1 rad" in angles.get_title().replace("\n", " ") and vlines(angles) == []


@pytest.mark.slow
def test_the_comparison_overlays_fixed_and_adaptive_on_the_same_axes(tmp_path, drawn):
    fixed, adaptive = _control_run(tmp_path, "fixed", 0.1), _control_run(tmp_path, "adaptive", 0.0)
    runs = [("fixed", fixed[0], fixed[1]), ("adaptive", adaptive[0], adaptive[1])]
    plot_comparison(runs, tmp_path / "comparison.png", "fixed vs adaptive TN-MPC")
    assert_pair(tmp_path / "comparison.png")
    fig = drawn["comparison.png"]
    th1, th2, shoulder, elbow = fig.axes
    title = th1.get_title().replace("\n", " ")
    assert "fixed vs adaptive" in title and "changed plant" in title
    for ax, target in ((th1, 0.7), (th2, -1.4)):
        (f,) = lines_with(ax, "fixed (UKF)")
        (a,) = lines_with(ax, "adaptive (JUKF)")
        assert_wrapped(f)
        assert_wrapped(a)
        assert hlines(ax) == pytest.approx([target])
        assert sorted(vlines(ax)) == pytest.approx([1.2, 1.5])  # the adaptive run's settle time, the switch
    label = lines_with(th1, "fixed")[0].get_label()
    assert "offset +0.100" in label and label.endswith("FAILED")  # the reason is in the run's own figure, not the legend
    for ax in (shoulder, elbow):
        assert {str(ln.get_label()) for ln in ax.get_lines()} >= {"fixed", "adaptive"}
        assert sorted(hlines(ax)) == pytest.approx([-1.5, 1.5])
    assert len({ax.get_xlim() for ax in fig.axes}) == 1


# -- evaluate and estimate figures --------------------------------------------------------------------------
@pytest.mark.slow
def test_evaluate_figures_wrap_angles_and_rmse_by_step_is_in_seconds(tmp_path, drawn):
    n = 400
    t = np.arange(n) * 0.01
    falling = np.stack([np.linspace(0.0, 9.0, n), np.linspace(0.0, -6.3, n)], axis=1)  # unwrapped, as in the data
    pred = falling + 0.05
    traces = [
        EvalTrace("free_fall", 3, t, falling, falling + 0.001, pred, [(0, n)]),
        EvalTrace("closed_loop", 1, t, 0.01 * np.ones((n, 2)), 0.01 * np.ones((n, 2)), np.full((n, 2), np.nan), [(0, 50), (100, 150)]),
    ]
    traces[1].predicted[:50] = 0.011
    traces[1].predicted[100:150] = 0.012
    result = {
        "rmse_by_step": {"closed_loop": [1e-4 * k for k in range(1, 51)], "free_fall": [1e-3 * k for k in range(1, 101)]},
        "model": {"path": "assets/models/tn_nominal", "arch": "tn"},
        "data": {"path": "runs/val", "seed": 7},
    }
    written = evaluate.write_plots(tmp_path, traces, result, dt=0.01)
    assert sorted(p.name for p in written) == sorted(p.name for f in evaluate.PLOTS for p in figure_paths(tmp_path / f))
    for name in evaluate.PLOTS:
        assert_pair(tmp_path / name)
    ff = drawn["free_fall.png"]
    assert "episode 3" in ff._suptitle.get_text() and "tn_nominal" in ff._suptitle.get_text()
    for ax, centre in zip(ff.axes, (np.pi, 0.0), strict=True):  # theta1 around hanging, theta2 around 0
        for label in ("true", "measured", "predicted"):
            (line,) = lines_with(ax, label)
            assert_wrapped(line, centre)
    theta2 = lines_with(ff.axes[1], "true")[0].get_ydata()
    assert np.nanmin(theta2) > -np.pi - 1e-12  # not -6.3 rad
    rmse = drawn["rmse_by_step.png"].axes[0]
    assert "RMSE" in rmse.get_title() and "tn_nominal" in rmse.get_title() and "(s)" in rmse.get_xlabel()
    (ff_line,) = lines_with(rmse, "free fall")
    assert ff_line.get_xdata()[0] == pytest.approx(0.01) and ff_line.get_xdata()[-1] == pytest.approx(1.0)


@pytest.mark.slow
def test_the_estimation_error_plot_fits_what_follows_the_skip(tmp_path, drawn):
    from tnctl.sim.episode import Episode

    n = 300
    t = np.arange(n + 1) * 0.01
    truth = np.zeros((n + 1, 4))
    ep = Episode(t, truth, np.zeros((n + 1, 2)), np.zeros((n, 2)), np.zeros((n, 2)))
    rng = np.random.default_rng(0)
    est = 0.01 * rng.normal(size=(n + 1, 4))
    est[:5] += 3.0  # the start transient: 300 times the rest
    traces = [EstimationTrace("ukf", est, np.ones((n + 1, 4)), np.zeros((n + 1, 4, 4)), np.zeros(n))]
    written = estimate.write_plots(str(tmp_path), ep, traces, skip=0.5, scenario="lqr scenario, nominal plant")
    assert len(written) == 4 and all(p.exists() for p in written)
    for name in estimate.PLOT_FILES:
        assert_pair(tmp_path / name)
    per_state = drawn["estimation_error.png"]
    assert "lqr scenario, nominal plant" in per_state.axes[0].get_title()
    for ax in per_state.axes:
        lo, hi = ax.get_ylim()
        assert 0.01 < hi < 0.1 and lo == -hi  # fitted to the noise after 0.5 s, not to the 3.0 at the start
        assert any("off scale" in txt.get_text() for txt in ax.texts)
    norm = drawn["estimation_error_norm.png"].axes[0]
    assert norm.get_ylim()[1] < 1.0 and "lqr scenario" in norm.get_title()


# -- the commands ----------------------------------------------------------------------------------------
@pytest.mark.slow
def test_estimate_and_robustness_commands_write_pdf_beside_png(tmp_path, capsys):
    plots = tmp_path / "plots"
    argv = ["estimate", "--dynamics", "analytic", "--duration", "1", "--plots", plots]
    code, out, err = run_cli(argv, capsys)
    assert code == 0, err
    for name in estimate.PLOT_FILES:
        assert_pair(plots / name)
        assert f"wrote {plots / name[:-4]}.pdf" in out
    r = tmp_path / "r"
    argv = ["robustness", "--out", r, "--controllers", "lqr", "--criteria", "delay", "--points", "2", "--duration", "1.5", "--workers", "1"]
    code, out, err = run_cli(argv, capsys)
    assert code == 0, err
    assert_pair(r / "delay.png")
