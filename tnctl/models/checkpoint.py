"""Trained models on disk: a folder with `weights.safetensors` and `config.json`, never a pickle.

`config.json` names the format and version, the architecture (`tn`, `mlp`, `lstm`, `esn`), the
architecture's config (normalisation included), the sha256 of the weights file, and whatever the
trainer adds (training settings, data hash, metrics, and optionally the `mechanism` it was
trained on: `{"name", "xml_sha256", "joints", "actuators"}`, see `check_mechanism`). Loading checks all of it before building
the model, so a tampered, truncated or incompatible folder is refused with one line
(`ConfigError`) instead of a half-loaded model. Folders are written to a temp folder beside the
target and renamed into place, so a crash never leaves a half-written model under the name.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NotRequired, TypeAlias, TypedDict

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import nn

from tnctl.models.baselines import ESNConfig, ESNModel, LSTMConfig, LSTMModel, MLPConfig, NextStateMLP
from tnctl.models.residual import ResidualConfig, ResidualTN
from tnctl.models.rigid import RigidConfig, RigidModel
from tnctl.models.tustin import TustinConfig, TustinNet, n_actuators
from tnctl.sim.errors import ConfigError
from tnctl.sim.io import atomic_directory, checked_payload, read_manifest, sha256_file, to_jsonable
from tnctl.sim.overrides import ASSETS
from tnctl.sim.params import ACTUATORS, JOINTS

FORMAT = "tnctl-model"
VERSION = 1
WEIGHTS_FILE = "weights.safetensors"
CONFIG_FILE = "config.json"
#: The shipped nominal Tustin-Net, loaded by default by the estimation and control commands.
DEFAULT_MODEL_DIR = ASSETS / "models" / "tn_nominal"


def shipped_model(mechanism: str = "double_pendulum") -> Path:
    """The shipped model of a mechanism (by name): `tn_nominal` for the double pendulum, else its Tustin-Net `tn_<name>`
    or, where it ships none, its identified rigid-body model `rigid_<name>` (the acrobot's and the pendubot's: no
    Tustin-Net balances them, docs/control.md). The path may not exist: a user's own mechanism ships none, and the
    caller says so."""
    if mechanism == "double_pendulum":
        return DEFAULT_MODEL_DIR
    tn = ASSETS / "models" / f"tn_{mechanism}"
    rigid = ASSETS / "models" / f"rigid_{mechanism}"
    return rigid if not (tn / CONFIG_FILE).is_file() and (rigid / CONFIG_FILE).is_file() else tn


def no_shipped_model(source: str, name: str, instead: str | None, given: str = "PlantSpec.mechanism") -> ConfigError:
    """The one-line error of a command that would load the shipped model of the mechanism `source` (named
    `name`; `given`: where the source came from) and finds none: a file never ships one; `instead` is what else the
    command offers (e.g. "EstimationSettings.dynamics 'analytic'"), if anything."""
    from tnctl.sim.model import shipped_name  # here: tnctl.sim.model compiles MJCF, which loading a model never needs

    if shipped_name(source) is None:
        what = f"{given} {source} is a file, and a file ships no model"
    else:
        what = f"mechanism {name!r} ships no model ({shipped_model(name)} is not there)"
    alternative = f", or {instead}" if instead else ""
    return ConfigError(f"{what}: pass model=DIR (one trained on it: tnctl collect, then tnctl train){alternative}")


#: Any model a folder holds: a state model (the Tustin-Net and the next-state MLP, its subclass; the identified
#: rigid-body model) or a sequence model.
AnyModel: TypeAlias = TustinNet | RigidModel | LSTMModel | ESNModel
#: What the estimators and the MPC predict with: a model of the state's next step.
LoadedModel: TypeAlias = TustinNet | RigidModel


# -- the mechanism a model was trained on ------------------------------------------------------------
class MechanismRecord(TypedDict):
    """What a model folder's `mechanism` entry records of the mechanism its training data came from.

    Attributes:
        name: the mechanism's name (`double_pendulum`, `acrobot`, ...).
        xml_sha256: sha256 of its MJCF as simulated (for the record: parameter sets change it, so it is not compared).
        joints: joint names, in state order (n).
        actuators: actuator names, in torque order (m <= n).
        angular: per joint, whether it is a hinge; only where some joint slides (absent: every joint a hinge).
    """

    name: str
    xml_sha256: str
    joints: list[str]
    actuators: list[str]
    angular: NotRequired[list[bool]]


#: What a model folder without a `mechanism` entry was trained on: every model saved before the entry existed.
DEFAULT_MECHANISM: MechanismRecord = {"name": "double_pendulum", "xml_sha256": "", "joints": list(JOINTS), "actuators": list(ACTUATORS)}


def mechanism_record(name: str, xml: str, joints: Sequence[str], actuators: Sequence[str]) -> MechanismRecord:
    """The `mechanism` entry for a model trained on mechanism `name` with MJCF text `xml`."""
    return {"name": name, "xml_sha256": hashlib.sha256(xml.encode()).hexdigest(), "joints": list(joints), "actuators": list(actuators)}


#: The attribute a trained or loaded model carries its mechanism record in (`save_model` records it).
MECHANISM_ATTR = "mechanism_record"


def mechanism_of(metadata: dict) -> MechanismRecord:
    """The mechanism a model's config.json (or `model_metadata`'s dict) records; the double pendulum if none.

    Raises:
        ConfigError: a `mechanism` entry without a name or with non-list joints / actuators.
    """
    rec = metadata.get("mechanism")
    if rec is None:
        return {**DEFAULT_MECHANISM, "joints": list(JOINTS), "actuators": list(ACTUATORS)}  # a copy: callers may edit it
    return _parse_mechanism(rec, "model config's mechanism entry")


def _parse_mechanism(rec: Any, what: str) -> MechanismRecord:
    ok = isinstance(rec, dict) and isinstance(rec.get("name"), str)
    ok = ok and all(isinstance(rec.get(k), list) and all(isinstance(v, str) for v in rec[k]) for k in ("joints", "actuators"))
    if not ok:
        raise ConfigError(f"{what} is malformed (needs a name and lists of joint and actuator names): {rec!r}")
    out: MechanismRecord = {
        "name": rec["name"], "xml_sha256": str(rec.get("xml_sha256", "")), "joints": rec["joints"], "actuators": rec["actuators"],
    }  # fmt: skip
    angular = rec.get("angular")
    if angular is not None:
        if not (isinstance(angular, list) and len(angular) == len(rec["joints"]) and all(isinstance(v, bool) for v in angular)):
            raise ConfigError(f"{what} is malformed (angular needs one true/false per joint): {rec!r}")
        out["angular"] = angular
    return out


def _describe(rec: MechanismRecord) -> str:
    return f"{rec['name']!r} (joints {', '.join(rec['joints']) or 'none'}; actuators {', '.join(rec['actuators']) or 'none'})"


def check_mechanism(metadata: dict, mechanism: MechanismRecord | dict, what: str) -> None:
    """Refuse a model trained on another mechanism than this run's.

    The joint and actuator names (their order and count) are compared: they fix what the model's state and
    torque entries mean. The mechanism's name and XML hash are not: parameter sets change the XML of the
    same mechanism, and a renamed copy of a mechanism with the same joints and actuators serves as well.

    Args:
        metadata: the model's config.json (`load_any`'s second result); without a `mechanism` entry, the double pendulum.
        mechanism: this run's mechanism, as `mechanism_record` builds it (`name`, `joints`, `actuators`).
        what: how the model is named in the error, e.g. `"model runs/tn"`.
    Raises:
        ConfigError: one line naming both mechanisms, when the joints or actuators differ.
    """
    trained = mechanism_of(metadata)
    run = _parse_mechanism(mechanism, "this run's mechanism record")
    if list(trained["joints"]) != list(run["joints"]) or list(trained["actuators"]) != list(run["actuators"]):
        raise ConfigError(f"{what} was trained on mechanism {_describe(trained)}; this run's mechanism is {_describe(run)}")

    # Same names, other joint kinds (a hinge where the model saw a slide): its inputs would mean something else.
    def kinds_of(rec: MechanismRecord) -> list[bool] | None:
        mask = rec.get("angular")
        return None if mask is None or all(mask) else list(mask)  # all hinges, recorded or not, are the same

    kinds = kinds_of(trained), kinds_of(run)
    if kinds[0] != kinds[1]:

        def text(mask: Any) -> str:
            return "all hinges" if mask is None else ", ".join("hinge" if a else "slide" for a in mask)

        raise ConfigError(f"{what} was trained on joints of kinds ({text(kinds[0])}); this run's mechanism has ({text(kinds[1])})")


# -- architectures ----------------------------------------------------------------------------------
def _registry() -> dict[str, tuple[type[AnyModel], Any]]:
    """arch name -> (model class, config class)."""
    return {
        "tn": (TustinNet, TustinConfig),
        "mlp": (NextStateMLP, MLPConfig),
        "lstm": (LSTMModel, LSTMConfig),
        "esn": (ESNModel, ESNConfig),
        "rigid": (RigidModel, RigidConfig),
        "residual": (ResidualTN, ResidualConfig),
    }


ARCHS = ("tn", "lstm", "esn", "mlp", "rigid", "residual")
#: The architectures that predict the state's next step (`load_model` returns them).
STATE_ARCHS = ("tn", "rigid", "residual")


def arch_of(model: nn.Module) -> str:
    for name, (cls, _) in _registry().items():
        if type(model) is cls:
            return name
    raise TypeError(f"not a tnctl model: {type(model).__name__}")


def build_model(arch: str, config: dict) -> AnyModel:
    """A fresh model of `arch` from its config dict (`ConfigError` on an unknown arch or bad config)."""
    reg = _registry()
    if arch not in reg:
        raise ConfigError(f"unknown arch {arch!r}; valid: {', '.join(ARCHS)}")
    cls, cfg_cls = reg[arch]
    try:
        cfg = cfg_cls.from_dict(config)
    except (TypeError, ValueError) as err:
        raise ConfigError(f"bad {arch} model config: {err}") from None
    return cls(cfg)


# -- save / load ------------------------------------------------------------------------------------
def save_model(model: AnyModel, out_dir: str | Path, metadata: dict | None = None, overwrite: bool = False) -> Path:
    """Write `model` (weights + config.json with `metadata` merged in) atomically into `out_dir`.

    The mechanism the model is for is recorded (what `check_mechanism` compares a file against): `metadata`'s
    `mechanism` entry, else the one the model carries (`MECHANISM_ATTR`: `train` and `load_any` set it), else none
    (the model then counts as the double pendulum's).

    Args:
        model: a `TustinNet`, a rigid-body or residual model, or one of the baselines.
        out_dir: the model folder.
        overwrite: replace it if it already holds a model (else that is refused, `ConfigError`).
        metadata: extra JSON-able fields (training settings, data hash, metrics, ...).
    """
    out_dir = Path(out_dir)
    arch = arch_of(model)
    metadata = dict(metadata or {})
    carried = getattr(model, MECHANISM_ATTR, None)
    if "mechanism" not in metadata and carried is not None:
        metadata["mechanism"] = dict(carried)
    tensors = {k: v.detach().contiguous().clone() for k, v in model.state_dict().items()}
    with atomic_directory(out_dir, CONFIG_FILE, "model folder", overwrite) as tmp:
        save_file(tensors, str(tmp / WEIGHTS_FILE))
        config = {
            **to_jsonable(metadata),
            "format": FORMAT,
            "version": VERSION,
            "arch": arch,
            "n_dof": model.config.n_dof,
            "n_u": n_actuators(model.config),
            "model_config": model.config.to_dict(),
            "weights_file": WEIGHTS_FILE,
            "weights_sha256": sha256_file(tmp / WEIGHTS_FILE),
            "weights_dtype": str(next(iter(tensors.values())).dtype).removeprefix("torch."),
        }
        (tmp / CONFIG_FILE).write_text(json.dumps(config, indent=2) + "\n")
    return out_dir


def read_config(path: str | Path, n_dof: int | None = None) -> dict:
    """The validated `config.json` of a model folder (format, version, arch, weights hash; `n_dof` if given)."""
    cfg_path, config = read_manifest(path, CONFIG_FILE, FORMAT, VERSION, "model", ("model_config", "weights_sha256", "n_dof"), n_dof)
    if config.get("arch") not in ARCHS:
        raise ConfigError(f"{cfg_path}: unknown arch {config.get('arch')!r}; valid: {', '.join(ARCHS)}")
    return config


def load_any(
    path: str | Path, *, n_dof: int | None = None, n_u: int | None = None, dtype: torch.dtype = torch.float64
) -> tuple[AnyModel, dict]:
    """Any tnctl model folder -> (model in eval mode, parameters frozen, in `dtype`; its config dict).

    `n_dof` and `n_u` (None: any) are the joints and actuators the caller needs; a folder saved before
    `n_u` was recorded has one actuator per joint.

    Raises:
        ConfigError: missing folder or files, wrong format/version/arch, `n_dof` or `n_u` mismatch, weights
            whose sha256 differs from config.json (tampered or truncated), or weights that do not
            fit the architecture.
    """
    path = Path(path)
    config = read_config(path, n_dof)
    weights = checked_payload(path, config, "weights_file", WEIGHTS_FILE, "weights_sha256", CONFIG_FILE)
    model = build_model(config["arch"], config["model_config"])
    if model.config.n_dof != config["n_dof"]:
        raise ConfigError(f"{path / CONFIG_FILE}: n_dof {config['n_dof']} disagrees with model_config")
    m = n_actuators(model.config)
    if config.get("n_u", m) != m:
        raise ConfigError(f"{path / CONFIG_FILE}: n_u {config['n_u']} disagrees with model_config")
    if n_u is not None and m != n_u:
        raise ConfigError(f"model {str(path)!r} has {m} actuators, expected {n_u}")
    try:
        tensors = load_file(str(weights))
        model.load_state_dict(tensors, strict=True)
    except (SafetensorError, RuntimeError, OSError) as err:
        raise ConfigError(f"{weights}: does not fit the {config['arch']} architecture: {str(err).splitlines()[0]}") from None
    model = model.to(dtype)
    model.eval()
    for p in model.parameters():
        p.requires_grad_(False)
    if "mechanism" in config:  # carried along, so that saving the model again records it
        setattr(model, MECHANISM_ATTR, mechanism_of(config))
    return model, config


def load_model(path: str | Path = DEFAULT_MODEL_DIR, *, n_dof: int = 2, n_u: int | None = None) -> LoadedModel:
    """The state model in `path` (default: the shipped nominal Tustin-Net): a Tustin-Net or an identified rigid-body
    model, float64, eval mode, frozen parameters.

    `n_u`: the actuators the caller needs (None: any; `check_mechanism` compares the names too)."""
    model, config = load_any(path, n_dof=n_dof, n_u=n_u)
    # The next-state MLP baseline subclasses TustinNet; it is no Tustin-Net.
    if isinstance(model, RigidModel) or (isinstance(model, TustinNet) and type(model) in (TustinNet, ResidualTN)):
        return model
    raise ConfigError(
        f"model {str(path)!r} is a {config['arch']!r} model; the estimators and the MPC take a Tustin-Net ('tn'), a rigid-body "
        "model ('rigid') or a residual one ('residual')"
    )
