import tnctl  # noqa: F401, I001  first: it sets MUJOCO_GL (headless) and OPENBLAS_NUM_THREADS before numpy loads

import os

import numpy as np
import pytest
import torch
from scipy.optimize import fsolve

from tnctl.estimation.base import Estimator
from tnctl.estimation.config import EstimatorConfig
from tnctl.models.checkpoint import load_model, save_model, shipped_model
from tnctl.models.tustin import TustinNet

from tnctl.sim.analytic import LagrangianModel
from tnctl.sim.lqr import LQRConfig, LQRController
from tnctl.sim.model import PlantSpec, build
from tnctl.sim.params import PhysicalParams

# Small tensors gain nothing from intra-op threads; on a shared 2-core machine they cost much more.
torch.set_num_threads(1)

# No progress lines unless a test asks for them (those set TNCTL_PROGRESS_SECONDS themselves): on a loaded machine a
# short run that passes 5 s prints one, and a test counting an error's lines saw two (`collect --lqr-init-speed 1e12`,
# refused after a progress line). In-process commands and the subprocesses the tests start both read it.
os.environ["TNCTL_PROGRESS_SECONDS"] = "1e9"


@pytest.fixture(scope="session")
def nominal():
    return build()


@pytest.fixture(scope="session")
def params(nominal):
    """The nominal plant's physical parameters."""
    return PhysicalParams.from_model(nominal.model)


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


def run_cli(argv, capsys):
    """Run `tnctl` in-process; returns (exit code, stdout, stderr)."""
    from tnctl.cli import main

    code = main([str(a) for a in argv])
    out = capsys.readouterr()
    return code, out.out, out.err


def lqr_steady_angles(mass2: float, target: np.ndarray) -> np.ndarray:
    """Where the nominal-plant LQR comes to rest on a plant with link 2 mass `mass2`: the angles at which
    the true plant's holding torque equals the LQR's `u_ss - K (x - x_target)` (analytic, no simulation)."""
    nominal = LQRController(LagrangianModel(PhysicalParams.from_model(build(PlantSpec()).model)), target, LQRConfig())
    true = LagrangianModel(PhysicalParams.from_model(build(PlantSpec(sets=(f"body/link2/mass={mass2}",))).model))
    k = nominal.gain[:, :2]
    return fsolve(lambda th: true.holding_torque(th) - nominal.u_ss + k @ (th - target), target, xtol=1e-12)


@pytest.fixture(scope="session")
def tiny_dataset(nominal, tmp_path_factory):
    """A dataset folder of 8 short episodes (all three kinds): (Dataset, path)."""
    from tnctl.learning.collect_config import CollectConfig
    from tnctl.learning.collection import collect

    cfg = CollectConfig(n_open_loop=3, n_lqr=3, n_lqr_target=2, duration=1.2, train_seconds=0.6, release=(0.2, 0.5))
    ds = collect(nominal, cfg, seed=21)
    path = tmp_path_factory.mktemp("data") / "tiny"
    ds.save(path)
    return ds, path


def one_line_error(code: int, err: str, *needles: str) -> str:
    """Assert the CLI's promise for bad input: exit 2, one line `tnctl: error: ...`, no traceback; return the line."""
    lines = [ln for ln in err.strip().splitlines() if ln]
    assert code == 2 and len(lines) == 1 and lines[0].startswith("tnctl: error:") and "Traceback" not in err, (code, err)
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
    return lines[0]


# -- filter test models and runs (the UKF, EKF and jUKF tests share them) ------------------------------
T64 = torch.float64


class ToyPendulum:
    """A strongly nonlinear 2-DOF model with the batched step interface (semi-implicit Euler)."""

    n_dof = 2
    dt = 0.01

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        th, w = x[:, :2], x[:, 2:]
        coupling = torch.sin(th[:, :1] - th[:, 1:]) * torch.tensor([[1.0, -1.0]], dtype=x.dtype)
        acc = -torch.stack([9.81 * torch.sin(th[:, 0]), 15.0 * torch.sin(th[:, 1])], 1) + 3.0 * coupling - 0.4 * w * w.abs() + 4.0 * u
        w_next = w + self.dt * acc
        return torch.cat([th + self.dt * w_next, w_next], 1)


class LinearModel:
    """x' = A x + B u, batched."""

    n_dof = 2
    dt = 0.01

    def __init__(self, rng: np.random.Generator) -> None:
        a = np.eye(4) + 0.01 * np.block([[np.zeros((2, 2)), np.eye(2)], [rng.standard_normal((2, 2)), -0.1 * np.eye(2)]])
        self.A, self.B = a, 0.01 * np.vstack([np.zeros((2, 2)), rng.standard_normal((2, 2))])
        self._a, self._b = torch.tensor(self.A), torch.tensor(self.B)

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return x @ self._a.T + u @ self._b.T


def random_tn(seed: int = 0, head_std: float = 0.03, hidden: int = 100) -> TustinNet:
    """A float64 Tustin-Net with random weights and a head big enough to make it clearly nonlinear."""
    torch.manual_seed(seed)
    from tnctl.models.tustin import TustinConfig

    tn = TustinNet(TustinConfig(hidden=hidden)).double()
    with torch.no_grad():
        tn.head.weight.normal_(0.0, head_std)
        tn.head.bias.normal_(0.0, head_std)
    return tn


def simulate(model, x0, steps: int, rng: np.random.Generator, u_scale: float = 1.0, meas_std: float = 0.002):
    """Truth `(T+1, 4)`, torques `(T, 2)` (piecewise constant), measurements `(T+1, 2)` from `model` itself."""
    xs = [torch.as_tensor(x0, dtype=T64)]
    us = np.repeat(rng.uniform(-u_scale, u_scale, (steps // 20 + 1, 2)), 20, axis=0)[:steps]
    with torch.no_grad():
        for k in range(steps):
            xs.append(model.step(xs[-1][None], torch.tensor(us[k : k + 1]))[0])
    x = torch.stack(xs).numpy()
    return x, us, x[:, :2] + meas_std * rng.standard_normal((steps + 1, 2))


def run_torch(est: Estimator, x0, us, ys) -> tuple[np.ndarray, np.ndarray]:
    est.reset(torch.tensor(x0))
    for k in range(len(us)):
        est.step(torch.tensor(us[k]), torch.tensor(ys[k + 1]))
    return est.x.numpy(), est.P.numpy()


CFG = EstimatorConfig(Q=(1e-6, 1e-6, 1e-3, 2e-3), R=(4e-6, 9e-6), P0=(1e-2, 1e-2, 0.5, 0.5), wrap_angles=False)


#: name -> (config overrides, whether the filter can still be expected to follow the truth)
ROBUST_CASES = {
    "tiny Q, huge R": (dict(Q=(1e-18, 1e-18, 1e-16, 1e-16), R=(1e3, 1e3)), False),
    "huge Q, tiny R": (dict(Q=(1e2, 1e2, 1e6, 1e6), R=(1e-14, 1e-14)), True),
    "near-singular P0": (dict(P0=((1.0, 1.0 - 1e-12, 0, 0), (1.0 - 1e-12, 1.0, 0, 0), (0, 0, 1e-14, 0), (0, 0, 0, 1e4))), True),
}


# -- figures -------------------------------------------------------------------------------------------
PNG, PDF = b"\x89PNG\r\n\x1a\n", b"%PDF"


def assert_pair(png) -> None:
    """`png` and the PDF beside it exist and are what they claim."""
    from tnctl.viz.figures import FORMATS, figure_paths

    assert FORMATS == ("png", "pdf")
    png, pdf = figure_paths(png)
    assert png.read_bytes()[:8] == PNG and png.stat().st_size > 5000, png
    assert pdf.read_bytes()[:4] == PDF and pdf.stat().st_size > 2000, pdf


@pytest.fixture(scope="session")
def tuned(tiny_dataset, tmp_path_factory):
    """A file from `tnctl tune-estimator` on the tiny dataset (a few iterations): its path."""
    _, data = tiny_dataset
    out = tmp_path_factory.mktemp("tuned") / "ukf.json"
    from tnctl.cli import main

    argv = ["tune-estimator", "--data", data, "--out", out, "--window", "40", "--skip", "10", "--batch", "4", "--val-windows", "4",
            "--iterations", "3", "--eval-every", "1", "--threads", "1"]  # fmt: skip
    assert main([str(a) for a in argv]) == 0
    return out


# -- the option sweeps (test_option_effects*.py) --------------------------------------------------------
#: Options of every recording command that cannot change a run: live viewing, tested in test_live.
LIVE_OPTIONS = {o: "live viewing (test_live)" for o in ("--headless", "--connect", "--serve", "--url", "--save", "--stdout", "--spawn")}
LIVE_OPTIONS |= {"--on-no-viewer": "live viewing (test_live)", "--live-every": "live viewing (test_live)"}


@pytest.fixture(scope="module")
def changed_model(tmp_path_factory):
    """The shipped net with its head scaled by 1.01: another model, as a user's retrained one would be."""
    net = load_model(shipped_model("nominal"))
    with torch.no_grad():
        net.head.weight.mul_(1.01)
    path = tmp_path_factory.mktemp("model") / "tn"
    save_model(net, path)
    return str(path)


@pytest.fixture(scope="session")
def quick_demo(tmp_path_factory, request):
    """`tnctl experiment demo --quick --out BASE/runs/demo`, run once for the whole suite (its xdist workers share it
    through a lock file in the run's temporary folder): (BASE, exit code, stdout, stderr). Read it, never change it."""
    import contextlib
    import io
    import json

    from filelock import FileLock

    from tnctl.cli import main

    shared = tmp_path_factory.getbasetemp()
    # xdist's workers have `workerinput` and their folders sit in the run's own; without xdist there is one process
    shared = shared.parent if hasattr(request.config, "workerinput") else shared
    base, done = shared / "quick_demo", shared / "quick_demo.json"
    with FileLock(str(shared / "quick_demo.lock")):
        if not done.exists():
            out, err = io.StringIO(), io.StringIO()
            with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
                code = main(["experiment", "demo", "--quick", "--out", str(base / "runs" / "demo")])
            done.write_text(json.dumps({"code": code, "out": out.getvalue(), "err": err.getvalue()}))
    r = json.loads(done.read_text())
    return base, r["code"], r["out"], r["err"]
