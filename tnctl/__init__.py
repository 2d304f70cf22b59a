"""tnctl: learning-based adaptive MPC of mechanical systems (Tustin-Nets, rigid-body models), and its CLI.

The names a user composes are here, loaded on first use (so that `import tnctl` and the CLI start fast):

    plant        PlantSpec, build, export_mjcf, Plant, PlantConfig
    data         CollectConfig, collect, Dataset
    models       TrainConfig, train, identify_model, save_model, load_model
    estimation   EstimatorConfig, make_estimator
    control      MPCConfig, MPC, assemble, build_controller
    episodes     ControlSettings, run_control, write_outputs

docs/library.md shows the whole pipeline on a user's MJCF file as one script.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # headless: never ask for a display
# numpy's OpenBLAS only ever sees matrices of a few rows here; its helper threads gain nothing and
# spin on a second core, slowing parallel episodes (docs/benchmarks.md, "Sweeps"). It must be set
# before numpy is first imported; torch's own threads are not affected.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

__version__ = "0.1.0"  # the one version source (pyproject.toml reads it)

from typing import TYPE_CHECKING, Any

#: Public name -> the module that defines it.
_EXPORTS = {
    "PlantSpec": "tnctl.sim.model", "build": "tnctl.sim.model", "Plant": "tnctl.sim.plant", "PlantConfig": "tnctl.sim.plant",
    "CollectConfig": "tnctl.learning.collect_config", "collect": "tnctl.learning.collection", "Dataset": "tnctl.learning.data",
    "TrainConfig": "tnctl.learning.training", "train": "tnctl.learning.training", "identify_model": "tnctl.learning.identify",
    "save_model": "tnctl.models.checkpoint", "load_model": "tnctl.models.checkpoint",
    "EstimatorConfig": "tnctl.estimation.config", "make_estimator": "tnctl.estimation.factory",
    "MPCConfig": "tnctl.control.mpc_config", "MPC": "tnctl.control.mpc", "assemble": "tnctl.control.assembly",
    "ControlSettings": "tnctl.experiments.control_settings", "run_control": "tnctl.experiments.closed_loop",
    "build_controller": "tnctl.experiments.closed_loop", "write_outputs": "tnctl.experiments.closed_loop",
}  # fmt: skip
#: Exported under another name than the module's.
_RENAMED = {"export_mjcf": ("tnctl.sim.model", "export")}
__all__ = [
    "MPC",
    "CollectConfig",
    "ControlSettings",
    "Dataset",
    "EstimatorConfig",
    "MPCConfig",
    "Plant",
    "PlantConfig",
    "PlantSpec",
    "TrainConfig",
    "__version__",
    "assemble",
    "build",
    "build_controller",
    "collect",
    "export_mjcf",
    "identify_model",
    "load_model",
    "make_estimator",
    "run_control",
    "save_model",
    "train",
    "write_outputs",
]

if TYPE_CHECKING:  # what type checkers and editors see; at run time `__getattr__` imports on first use
    from tnctl.control.assembly import assemble
    from tnctl.control.mpc import MPC
    from tnctl.control.mpc_config import MPCConfig
    from tnctl.estimation.config import EstimatorConfig
    from tnctl.estimation.factory import make_estimator
    from tnctl.experiments.closed_loop import build_controller, run_control, write_outputs
    from tnctl.experiments.control_settings import ControlSettings
    from tnctl.learning.collect_config import CollectConfig
    from tnctl.learning.collection import collect
    from tnctl.learning.data import Dataset
    from tnctl.learning.identify import identify_model
    from tnctl.learning.training import TrainConfig, train
    from tnctl.models.checkpoint import load_model, save_model
    from tnctl.sim.model import PlantSpec, build
    from tnctl.sim.model import export as export_mjcf
    from tnctl.sim.plant import Plant, PlantConfig


def __getattr__(name: str) -> Any:
    import importlib

    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name]), name)
    elif name in _RENAMED:
        module, attr = _RENAMED[name]
        value = getattr(importlib.import_module(module), attr)
    else:
        raise AttributeError(f"module 'tnctl' has no attribute {name!r}")
    globals()[name] = value  # once
    return value


def __dir__() -> list[str]:
    return __all__
