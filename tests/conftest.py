import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

from sim.model import build  # noqa: E402

# Small tensors gain nothing from intra-op threads; on a shared 2-core machine they cost ~10x.
torch.set_num_threads(1)


@pytest.fixture(scope="session")
def nominal():
    return build()


@pytest.fixture(scope="session")
def params(nominal):
    """The nominal plant's physical parameters."""
    from sim.params import PhysicalParams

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
