import tnctl  # noqa: F401, I001  first: it sets MUJOCO_GL (headless) and OPENBLAS_NUM_THREADS before numpy loads

import numpy as np
import pytest
import torch
from scipy.optimize import fsolve

from sim.analytic import LagrangianModel
from sim.lqr import LQRConfig, LQRController
from sim.model import ModelSpec, build
from sim.params import PhysicalParams

# Small tensors gain nothing from intra-op threads; on a shared 2-core machine they cost much more.
torch.set_num_threads(1)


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
    nominal = LQRController(LagrangianModel(PhysicalParams.from_model(build(ModelSpec()).model)), target, LQRConfig())
    true = LagrangianModel(PhysicalParams.from_model(build(ModelSpec(sets=(f"body/link2/mass={mass2}",))).model))
    k = nominal.gain[:, :2]
    return fsolve(lambda th: true.holding_torque(th) - nominal.u_ss + k @ (th - target), target, xtol=1e-12)


@pytest.fixture(scope="session")
def tiny_dataset(nominal, tmp_path_factory):
    """A dataset folder of 8 short episodes (all three kinds): (Dataset, path)."""
    from tnctl.learning.data import CollectConfig, collect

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
