"""`tnctl.viz.recording`: named recordings with properties, every series in a view, and writes that fail loudly."""

import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import rerun.blueprint as rrb
from conftest import run_cli
from rrd_helpers import (
    ViewSpec,
    application_id,
    blueprint_views,
    recording_name,
    recording_properties,
    rrd_entities,
    rrd_scalars,
    rrd_text_log,
    rrd_views,
    unshown,
    view_shows,
)

from tnctl.sim.episode import Episode
from tnctl.sim.model import build
from tnctl.viz.events import episode_events, event_kind, outcome_events
from tnctl.viz.recording import Recording, episode_blueprint, log_episode, property_values

ROOT = Path(__file__).resolve().parent.parent


def test_view_queries_follow_the_viewers_rules():
    v = ViewSpec("TimeSeries", "/world", ("+ $origin/**", "- /world/roads/**", "+ /world/roads/main", "+ /a/*/b"))
    assert view_shows(v, "/world") and view_shows(v, "/world/car/driver")
    assert not view_shows(v, "/world/roads") and not view_shows(v, "/world/roads/side")
    assert view_shows(v, "/world/roads/main")
    assert not view_shows(v, "/a/x/b")  # rerun has no `*` wildcard inside a path: this rule matches nothing real
    assert not view_shows(v, "/other")
    root = ViewSpec("TimeSeries", "/", ("$origin/**",))
    assert view_shows(root, "/anything/deep") and view_shows(ViewSpec("TimeSeries", "/", ("+ /x",)), "/x")
    assert not view_shows(ViewSpec("TimeSeries", "/", ("+ /x",)), "/x/y")
    # equally specific rules: the last one wins
    assert not view_shows(ViewSpec("TimeSeries", "/", ("+ /x", "- /x")), "/x")


def test_a_series_logged_without_a_view_is_reported(tmp_path):
    path = tmp_path / "r.rrd"
    bp = rrb.Blueprint(rrb.TimeSeriesView(origin="/shown"), rrb.TextLogView(origin="/log"))
    with Recording(path, bp) as rec:
        t = np.arange(3) * 0.01
        rec.scalars("/shown/a", t, t)
        rec.scalars("/hidden/b", t, t)
        rec.events("/shown/log", [(0.0, "in a time-series view only")])
        rec.events("/log", [(0.0, "shown")])
    assert unshown(path) == ["/hidden/b", "/shown/log"]  # a text log needs a text-log view


def test_a_simulate_recording_is_named_carries_its_settings_and_shows_every_series(tmp_path, capsys):
    rrd = tmp_path / "lqr_release.rrd"
    argv = ["simulate", "--duration", "1", "--release-at", "0.5", "--target", "theta1=0.2", "--params", "changed", "--rrd", rrd]
    code, _, err = run_cli(argv, capsys)
    assert code == 0, err
    assert application_id(rrd) == "tnctl" and recording_name(rrd) == "lqr_release"
    props = recording_properties(rrd)
    assert props["run"] == {"command": "simulate", "params": "changed"}
    assert props["settings"]["controller"] == "lqr" and props["settings"]["release_at"] == "0.5"
    assert props["settings"]["target.shoulder"] == "0.2" and props["settings"]["sets"] == "[]" and props["settings"]["seed"] == "0"
    assert props["outcome"]["status"] == "ok"
    # the file's blueprint is the one the command built, and it shows everything logged
    assert sorted(rrd_views(rrd), key=repr) == sorted(blueprint_views(episode_blueprint(build().mechanism)), key=repr)
    assert unshown(rrd) == []
    entities = rrd_entities(rrd)
    for path in ("/target/shoulder", "/target/elbow", "/limits/shoulder_min", "/limits/shoulder_max", "/limits/elbow_max"):
        assert path in entities, path
    t, v = rrd_scalars(rrd, "/target/shoulder")
    assert len(t) == 101 and set(v) == {0.2}
    t, v = rrd_scalars(rrd, "/limits/elbow_min")
    assert len(t) == 100 and set(v) == {-1.5}  # over the torques' 100 intervals
    assert rrd_text_log(rrd) == [(0.5, "release: lqr controller released: free fall", "WARN")]


def test_zero_torque_has_no_set_point(tmp_path, capsys):
    rrd = tmp_path / "z.rrd"
    assert run_cli(["simulate", "--controller", "zero", "--duration", "0.5", "--rrd", rrd], capsys)[0] == 0
    entities = rrd_entities(rrd)
    assert "/target/shoulder" not in entities and "/limits/shoulder_max" in entities and unshown(rrd) == []


def test_properties_flatten_nested_settings():
    flat = property_values({"a": {"b": 1, "c": [1, 2]}, "d": None, "e": "x", "f": True, "g": (0.5, "s", ())})
    assert flat == {"a.b": "1", "a.c": "[1, 2]", "d": "null", "e": "x", "f": "true", "g": '[0.5, "s", []]'}


def test_events_are_classified_and_the_outcome_read_from_the_metrics():
    assert event_kind("plant switched to changed") == "switch"
    assert event_kind("lqr controller released: free fall") == "release"
    assert event_kind("state diverged; episode stopped") == "diverged"
    assert event_kind("diverged: a joint speed exceeded 50 rad/s; episode stopped") == "diverged"
    ok = outcome_events({"success": True, "settle_time_s": 1.234, "status": "ok"}, 5.0)
    assert ok == [(1.234, "settled: within tolerance from 1.23 s on", "INFO"), (5.0, "success", "INFO")]
    failed = outcome_events({"success": False, "settle_time_s": None, "failure_reason": "offset 0.08 rad", "status": "ok"}, 5.0)
    assert failed == [(5.0, "failed: offset 0.08 rad", "ERROR")]
    from_json = episode_events([{"time": 2.0, "event": "plant switched to changed"}])
    assert from_json == [(2.0, "switch: plant switched to changed", "WARN")]
    diverged = outcome_events({"success": False, "settle_time_s": None, "status": "diverged"}, 2.0)
    assert diverged == [(2.0, "failed: episode diverged", "ERROR")]


def _episode(n: int = 2000) -> Episode:
    t = np.arange(n + 1) * 0.01
    return Episode(t, np.zeros((n + 1, 4)), np.zeros((n + 1, 2)), np.zeros((n, 2)), np.zeros((n, 2)))


def test_a_recording_that_fails_midway_leaves_nothing(tmp_path):
    path = tmp_path / "r.rrd"

    def fail_midway() -> None:
        with Recording(path, episode_blueprint(build().mechanism)) as rec:
            rec.scalars("/state/theta1", np.arange(3) * 0.01, np.zeros(3))
            raise RuntimeError("boom")

    with pytest.raises(RuntimeError, match="boom"):
        fail_midway()
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
def test_a_write_failure_is_an_oserror_at_close_and_leaves_the_old_file(tmp_path):
    """A real failed write (the file-size limit of the process, as a full disk would): rerun's own file sink
    only logged such errors from its thread and the truncated file was renamed into place."""
    target = tmp_path / "r.rrd"
    target.write_bytes(b"old")
    script = textwrap.dedent(
        f"""
        import resource, signal, sys
        import numpy as np
        import tnctl
        from tnctl.sim.model import build
        from tnctl.viz.recording import Recording, episode_blueprint
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write beyond the limit then fails with EFBIG
        rec = Recording({str(target)!r}, episode_blueprint(build().mechanism), name="big")
        rec.scalars("/state/theta1", np.arange(20000) * 0.01, np.random.default_rng(0).normal(size=20000))
        resource.setrlimit(resource.RLIMIT_FSIZE, (20000, resource.getrlimit(resource.RLIMIT_FSIZE)[1]))
        try:
            rec.close()
        except OSError as err:
            print("OSError", err.errno)
            sys.exit(0)
        print("no error")
        """
    )
    env = {"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin", "HOME": str(tmp_path)}
    res = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, cwd=ROOT, timeout=120)
    assert res.stdout.strip() == "OSError 27", res.stdout + res.stderr  # EFBIG
    assert [p.name for p in tmp_path.iterdir() if p.suffix or p.name.startswith(".")] == ["r.rrd"]
    assert target.read_bytes() == b"old"


def test_a_recording_written_from_memory_reads_back_whole(tmp_path):
    path = tmp_path / "r.rrd"
    ep = _episode(300)
    plant = build()
    with Recording(path, episode_blueprint(plant.mechanism), name="mem", properties={"run": {"command": "test"}}) as rec:
        log_episode(rec, ep, plant, target=(0.1, -0.2), extra_events=outcome_events({"success": True, "settle_time_s": 0.5}, 3.0))
    assert recording_name(path) == "mem" and recording_properties(path)["run"] == {"command": "test"}
    t, _v = rrd_scalars(path, "/state/shoulder")
    assert len(t) == 301 and t[-1] == pytest.approx(3.0)
    assert [e[1] for e in rrd_text_log(path)] == ["settled: within tolerance from 0.50 s on", "success"]
    assert unshown(path) == []


def test_a_failed_recording_write_is_one_line_from_the_cli(tmp_path, capsys, monkeypatch):
    """Disk full when the recording is written at the end: one line, exit 2, no file, the other outputs as they were."""
    real = Path.write_bytes

    def full(self, data):
        if self.name.endswith(".tmp.rrd"):
            raise OSError(28, "No space left on device", str(self))
        return real(self, data)

    monkeypatch.setattr(Path, "write_bytes", full)
    rrd = tmp_path / "s.rrd"
    code, _out, err = run_cli(["simulate", "--duration", "0.5", "--rrd", rrd], capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1 and "No space left on device" in err, err
    assert "Traceback" not in err and list(tmp_path.iterdir()) == []
