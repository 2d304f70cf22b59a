"""The cart double pendulum's track: the constrained MPC keeps the cart inside where the unconstrained one runs
into the end stop (docs/control.md, "State constraints: the cart on its track")."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import run_cli

#: The documented scenario: the cart 0.3 m from the end of its +-1 m track, the poles leaning 0.1 rad outward
#: (towards +x). Catching them takes the cart further out first; a 0.2 s horizon sees the track's end coming.
SCENARIO = ["control", "--mechanism", "cart_double_pendulum", "--controller", "mpc-analytic", "--r", "1e-4",
            "--horizon", "20", "--init", "cart=0.7,hinge1=0.1", "--duration", "4", "--meas-noise", "0"]  # fmt: skip


@pytest.mark.slow
def test_the_constrained_mpc_keeps_the_cart_on_its_track_where_the_unconstrained_one_hits_the_stop(tmp_path, capsys):
    runs = {}
    # The free run reaches the stop at 0.44 s, 6.4 mm past it at most, as over 1.5 s: 0.8 s of it are enough (the design
    # model's MPC steps in ~30 ms).
    for name, extra in (("free", ["--no-state-constraints", "--duration", "0.8"]), ("bounded", [])):
        out = tmp_path / f"{name}.json"
        npz = tmp_path / f"{name}.npz"
        code, text, _ = run_cli([*SCENARIO, *extra, "--json", out, "--out", npz], capsys)
        runs[name] = (code, json.loads(out.read_text()), np.load(npz), text)
    code, met, arr, text = runs["free"]
    cart = arr["true_state"][:, 0]
    # Without bounds the cart goes past +1 m: MuJoCo's joint limit engages, and that is a failure.
    assert code == 1 and not met["success"] and "end stop of joint 'cart'" in text
    assert cart.max() > 1.0 + 1e-3 and met["end_stop_violation"] == pytest.approx(cart.max() - 1.0, rel=1e-6)
    assert met["max_constraint_violation"] >= met["end_stop_violation"] > 1e-3
    code, met, arr, text = runs["bounded"]
    cart = arr["true_state"][:, 0]
    # With the file's range as a bound the cart stays inside (to MuJoCo's soft limit, < 0.1 mm) and the poles balance.
    assert code == 0 and met["success"], text
    assert cart.max() < 1.0 + 1e-4 and met["end_stop_violation"] < 1e-4
    assert met["constraint_active_fraction"] > 0.0
    assert np.all(np.abs(arr["true_state"][-1, :3]) < 0.01)


@pytest.mark.slow
def test_the_learned_rigid_body_model_and_the_ukf_keep_the_cart_off_the_end_stop(tmp_path, capsys):
    """The same scenario on the shipped identified model with the UKF from the cart's 0.5 mm encoders: a bound 1 cm
    inside the track (the estimate's error is the margin's reason) keeps the true cart off the end stop; without
    bounds it runs into it."""
    model = Path(__file__).resolve().parent.parent / "assets" / "models" / "rigid_cart_double_pendulum"
    learned = [*SCENARIO[:3], "--model", model, *SCENARIO[5:-2]]
    runs = {}
    for name, extra in (("free", ["--no-state-constraints"]), ("bounded", ["--state-bound", "cart=-0.99:0.99"])):
        out, npz = tmp_path / f"{name}.json", tmp_path / f"{name}.npz"
        code, text, _ = run_cli([*learned, *extra, "--json", out, "--out", npz], capsys)
        runs[name] = (code, json.loads(out.read_text()), np.load(npz), text)
    code, met, arr, text = runs["free"]
    assert code == 1 and "end stop of joint 'cart'" in text and arr["true_state"][:, 0].max() > 1.0 + 1e-3
    code, met, arr, text = runs["bounded"]
    assert code == 0 and met["success"] and met["end_stop_violation"] == 0.0, text
    assert met["settings"]["estimator"] == "ukf" and arr["true_state"][:, 0].max() < 0.995
