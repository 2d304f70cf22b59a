"""`--realtime`: the pacer's schedule and its accounting (no timing thresholds here: tools/bench_realtime.py measures)."""

from __future__ import annotations

import json

import pytest
from conftest import run_cli

from tnctl.cli.argv import control_argv
from tnctl.sim.pacing import Pacer


class VirtualClock:
    """`time` for the pacer on a clock of its own: each reading advances it 1 us (so a spin makes progress) and
    `sleep` advances it by its argument. The schedule is then exact, whatever else the machine runs (on the wall
    clock a loaded CI machine started a step 5 ms late by preemption alone)."""

    def __init__(self) -> None:
        self.now = 100.0

    def perf_counter(self) -> float:
        self.now += 1e-6
        return self.now

    thread_time = perf_counter

    def sleep(self, dt: float) -> None:
        self.now += dt


def test_a_step_longer_than_its_period_is_a_miss_and_the_schedule_does_not_drift(monkeypatch):
    import tnctl.sim.pacing as pacing

    clock = VirtualClock()
    monkeypatch.setattr(pacing, "time", clock)
    T = 0.005
    pacer = Pacer(period=T)
    for k in range(6):
        pacer.wait(k)
        if k == 2:
            clock.sleep(0.012)  # more than two periods of work: this step misses, so does the next (it starts after
            # its own deadline), and the one after starts late but ends in time
        pacer.done(k)
    s = pacer.summary()
    assert s["steps"] == 6 and s["deadline_misses"] == 2 and s["slack_ms_min"] == pytest.approx(-7.0, abs=0.01)
    t0 = pacer.starts[0]
    late = pacer.ends[2] - t0  # step 2's work ended at 10 + 12 ms
    assert late == pytest.approx(0.022, abs=1e-5)
    # absolute schedule: a step starts at its slot, or at once when the one before it ended after that slot;
    # after the late one the loop is back on its slots (step 5 at 25 ms, not 22 + 5)
    expected = [0.0, T, 2 * T, late, late, 5 * T]
    assert [start - t0 for start in pacer.starts] == pytest.approx(expected, abs=1e-5)


def test_control_realtime_reports_the_loops_timing_and_round_trips(tmp_path, capsys):
    from tnctl.cli import build_parser
    from tnctl.cli.control import settings_from_args

    out = tmp_path / "c.json"
    code, text, err = run_cli(["control", "--controller", "lqr", "--duration", "0.2", "--realtime", "--json", out], capsys)
    assert code in (0, 1), err
    rt = json.loads(out.read_text())["realtime"]
    assert rt["steps"] == 20 and rt["wall_s"] >= 0.19 and "real time: 20 steps" in text
    assert {"deadline_misses", "period_jitter_ms_p99", "period_jitter_ms_max", "slack_ms_median", "slack_ms_min"} <= set(rt)
    settings = settings_from_args(build_parser("control").parse_args(["control", "--realtime"]))
    assert settings.realtime and "--realtime" in control_argv(settings)
    code, _, _ = run_cli(["control", "--controller", "lqr", "--duration", "0.2", "--json", out], capsys)
    assert json.loads(out.read_text())["realtime"] is None  # without the flag: as fast as possible, nothing paced


def test_simulate_realtime_reports_the_loops_timing_only_when_asked(tmp_path, capsys):
    out = tmp_path / "s.json"
    code, text, err = run_cli(["simulate", "--duration", "0.2", "--realtime", "--json", out], capsys)
    assert code == 0, err
    rt = json.loads(out.read_text())["realtime"]
    assert rt["steps"] == 20 and rt["wall_s"] >= 0.19 and "real time: 20 steps" in text
    code, text, _ = run_cli(["simulate", "--duration", "0.2", "--json", out], capsys)
    assert "realtime" not in json.loads(out.read_text()) and "real time" not in text


def test_a_paced_episode_runs_with_the_heap_frozen_out_of_the_collectors_sight_and_gives_it_back(nominal):
    """`quiet_collector`: the objects alive before a paced loop are frozen (a full collection over them stalled a
    swing-up's step by 170-217 ms); an unpaced episode leaves the collector alone, and both end with nothing frozen."""
    import gc

    import numpy as np

    from tnctl.sim.controllers import ZeroController
    from tnctl.sim.episode import run_episode
    from tnctl.sim.plant import Plant, PlantConfig

    def frozen_counts(pacer: Pacer | None) -> list[int]:
        seen: list[int] = []
        plant = Plant(nominal, PlantConfig())
        run_episode(plant, ZeroController(2), np.zeros(4), 0.05, pacer=pacer, on_step=lambda *_: seen.append(gc.get_freeze_count()))
        return seen

    paced, unpaced = frozen_counts(Pacer(0.01)), frozen_counts(None)
    assert len(paced) == len(unpaced) == 5 and min(paced) > 0 and max(unpaced) == 0
    assert gc.get_freeze_count() == 0
