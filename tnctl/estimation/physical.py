"""The adaptive UKF of a rigid-body model: the mechanism's state and its physical parameters, estimated together.

The Tustin-Net's adaptive UKF (`tnctl.estimation.jukf`) adapts the net's last layer: a changed mass is spread over
its 202 head weights. A rigid-body model (`tnctl.models.rigid.RigidModel`) carries the mechanism's physics, so
the same filter can adapt the physical quantities themselves: a payload on link 2 is one parameter, its mass.

The adapted parameters are log-factors `p` on the identified values (`value = nominal * exp(p)`, 0 at the start),
one per chosen quantity (`EstimatorConfig.adapt`, docs/estimation.md "Adapting physical parameters"):

* `mass:BODY`     the body's mass, its centre of mass and inertia about it kept;
* `com:BODY`      the centre of mass's distance from the body's origin, mass and inertia about it kept;
* `inertia:BODY`  the inertia about the centre of mass;
* `damping:JOINT`, `armature:JOINT`, `frictionloss:JOINT`  the joint's own.

`mass`, `com`, ... alone name that quantity of every body or joint; `all` every quantity whose identified value
is not 0 (a factor on 0 changes nothing). A factor keeps each quantity's sign and each inertia valid, so every
sigma point is a physical model. The augmented state is `z = [x (2n), p (m)]` with random-walk dynamics
`p(k+1) = p(k) + v` (variance `EstimatorConfig.phys_Q` per step, prior `phys_P0`); the filter is the UKF on it,
all `2(2n + m) + 1` sigma points propagated in one call of `RigidModel.step_with_params`.
"""

from __future__ import annotations

import re
from typing import Any

import torch

from tnctl.estimation.base import FilterBase, check_dynamics
from tnctl.estimation.config import DTYPE, STATE_PER_JOINT, EstimatorConfig
from tnctl.estimation.sigma_points import SymmetricSigmaPoints, make_sigma_points
from tnctl.estimation.unscented import make_space, unscented_transform
from tnctl.sim.errors import ConfigError

#: The physical quantities a rigid-body model's jUKF adapts: per body, then per joint.
BODY_QUANTITIES = ("mass", "com", "inertia")
JOINT_QUANTITIES = ("damping", "armature", "frictionloss")
QUANTITIES = BODY_QUANTITIES + JOINT_QUANTITIES
#: Tokens of `EstimatorConfig.adapt` on a rigid-body model.
PHYSICAL_FORMS = ("all", *QUANTITIES, *(f"{q}:NAME" for q in QUANTITIES))
PHYSICAL_TOKEN = re.compile(rf"^({'|'.join(QUANTITIES)})(:[A-Za-z0-9_.-]+)?$")


#: The 3 x 3 identity, and the (row, column) indices of a symmetric 3 x 3 matrix's diagonal and upper entries in
#: INERTIAL_FIELDS order, made once: the factor map runs twice a control step, and building them costs more than its
#: arithmetic.
_EYE3 = torch.eye(3, dtype=DTYPE)
_DIAGONAL = (torch.tensor([0, 1, 2]), torch.tensor([0, 1, 2]))
_UPPER = (torch.tensor([0, 0, 1]), torch.tensor([1, 2, 2]))


def _cross_matrix_terms(c: Any) -> Any:
    """`|c|^2 1 - c c'` `(..., 3, 3)` of `c` `(..., 3)` (the parallel-axis term per unit mass)."""
    eye = _EYE3 if c.dtype == DTYPE else torch.eye(3, dtype=c.dtype)
    return (c * c).sum(-1)[..., None, None] * eye - c[..., :, None] * c[..., None, :]


class PhysicalParameters:
    """The map from log-factors `p (B, m)` on chosen physical quantities to the model's parameters `phi (B, P)`.

    Args:
        model: the rigid-body model (its parameters now are the nominal ones).
        adapt: comma-separated tokens of `PHYSICAL_FORMS`.

    Raises:
        ConfigError: a token names no body or joint of the model, a quantity whose value is 0, or nothing at all.
    """

    def __init__(self, model: Any, adapt: str) -> None:
        tree = model.tree
        self.nb, self.n = tree.nb, tree.n
        phi = model.phi.detach().to(DTYPE)
        body = phi[: 10 * self.nb].reshape(self.nb, 10)
        self.m0 = body[:, 0].clone()  # (nb,)
        self.c0 = body[:, 1:4] / self.m0[:, None]  # (nb, 3) centres of mass in the body frames
        io = torch.zeros(self.nb, 3, 3, dtype=DTYPE)
        for k, (i, j) in enumerate(((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))):
            io[:, i, j] = io[:, j, i] = body[:, 4 + k]
        self.ic0 = io - self.m0[:, None, None] * _cross_matrix_terms(self.c0)  # (nb, 3, 3) about the centres of mass
        self.joint0 = phi[10 * self.nb :].reshape(self.n, 3).clone()  # (n, 3) damping, armature, friction loss
        joint_names = tuple(model.joint_names) or tuple(f"joint{j}" for j in range(self.n))
        values: dict[str, float] = {}
        for b, name in enumerate(tree.body_names):
            values |= {
                f"mass:{name}": float(self.m0[b]),
                f"com:{name}": float(torch.linalg.vector_norm(self.c0[b])),
                f"inertia:{name}": float(torch.linalg.matrix_norm(self.ic0[b])),
            }
        for j, name in enumerate(joint_names):
            values |= {f"{q}:{name}": float(self.joint0[j, k]) for k, q in enumerate(JOINT_QUANTITIES)}
        chosen: list[str] = []
        for token in (t.strip() for t in adapt.split(",")):
            kind, _, element = token.partition(":")
            if token == "all":
                chosen += [key for key, v in values.items() if v != 0.0]
            elif kind in QUANTITIES and not element:
                chosen += [key for key, v in values.items() if key.startswith(f"{kind}:") and v != 0.0]
            elif kind in QUANTITIES:
                if token not in values:
                    what, whats = ("body", "bodies") if kind in BODY_QUANTITIES else ("joint", "joints")
                    names = tree.body_names if kind in BODY_QUANTITIES else joint_names
                    raise ConfigError(
                        f"EstimatorConfig.adapt {token!r}: the model has no {what} {element!r}; its {whats}: {', '.join(names)}"
                    )
                if values[token] == 0.0:
                    raise ConfigError(
                        f"EstimatorConfig.adapt {token!r}: the model's {kind} of {element!r} is 0, which a factor cannot change"
                    )
                chosen.append(token)
            else:
                forms = ", ".join(PHYSICAL_FORMS)
                raise ConfigError(f"EstimatorConfig.adapt {token!r}: not a physical quantity of a rigid-body model; valid forms: {forms}")
        self.names: tuple[str, ...] = tuple(dict.fromkeys(chosen))  # each once, in the order named
        if not self.names:
            raise ConfigError(f"EstimatorConfig.adapt {adapt!r} names no physical quantity whose value is not 0")
        self.values = {key: values[key] for key in self.names}
        # Column of each adapted factor in the factor table `(B, 3 nb + 3 n)`: per body mass, com, inertia; per joint its three.
        slot = {f"{q}:{name}": 3 * b + k for b, name in enumerate(tree.body_names) for k, q in enumerate(BODY_QUANTITIES)}
        slot |= {f"{q}:{name}": 3 * self.nb + 3 * j + k for j, name in enumerate(joint_names) for k, q in enumerate(JOINT_QUANTITIES)}
        self._cols = torch.tensor([slot[key] for key in self.names])
        self._width = 3 * (self.nb + self.n)

    def __len__(self) -> int:
        return len(self.names)

    def phi(self, p: torch.Tensor) -> torch.Tensor:
        """`(B, m)` log-factors -> `(B, 10 nb + 3 n)` the model's parameters with those quantities scaled."""
        B = p.shape[0]
        log_f = p.new_zeros(B, self._width).index_copy(1, self._cols, p)
        f = torch.exp(log_f)
        fb = f[:, : 3 * self.nb].reshape(B, self.nb, 3)
        m = self.m0 * fb[:, :, 0]  # (B, nb)
        c = self.c0 * fb[:, :, 1:2]  # (B, nb, 3)
        io = self.ic0 * fb[:, :, 2, None, None] + m[..., None, None] * _cross_matrix_terms(c)  # (B, nb, 3, 3)
        body = torch.cat(
            [m[..., None], m[..., None] * c, io[..., _DIAGONAL[0], _DIAGONAL[1]], io[..., _UPPER[0], _UPPER[1]]], dim=-1
        )  # (B, nb, 10) in INERTIAL_FIELDS order
        joint = self.joint0 * f[:, 3 * self.nb :].reshape(B, self.n, 3)
        return torch.cat([body.reshape(B, -1), joint.reshape(B, -1)], dim=1)

    def physical(self, p: torch.Tensor) -> dict[str, float]:
        """The adapted quantities' values at log-factors `p (m,)` (what a report shows): a mass in kg, a centre of mass's
        distance from the body's origin in m, an inertia's Frobenius norm in kg m^2, a joint's own value."""
        return {key: v * float(torch.exp(p[i])) for i, (key, v) in enumerate(self.values.items())}


class PhysicalAdaptiveUKF(FilterBase):
    """Adaptive UKF of the state and log-factors on a rigid-body model's physical quantities.

    `x` is `[theta_1..theta_n, omega_1..omega_n, p...]` (`(2n + m,)`); `phi` the model's parameters at `p`, ready
    for the MPC's copy of the model (`tnctl.control.hooks.PhysicalToModel`).

    Args:
        model: the rigid-body model of n joints (its parameters at construction are the nominal ones).
        config: noises (`Q`, `P0` for the state, sized by n; `phys_Q`, `phys_P0` for `p`), sigma points, `adapt`.
        points: override the sigma-point strategy (dimension `2n + m`).
    """

    kind = "jukf"

    def __init__(self, model: Any, config: EstimatorConfig | None = None, *, points: SymmetricSigmaPoints | None = None) -> None:
        config = config or EstimatorConfig()
        super().__init__(config)
        if not callable(getattr(model, "step_with_params", None)):
            raise ConfigError(f"the physical jukf adapts a rigid-body model's parameters; {type(model).__name__} has none")
        n_dof, n_u = check_dynamics(self.kind, model)
        k = STATE_PER_JOINT * n_dof
        self.model = model
        # "all" is every head parameter on a Tustin-Net and every physical quantity here: the default serves both.
        self.params = PhysicalParameters(model, config.adapt)
        self.m = len(self.params)
        self._set_sizes(n_dof, n_u, k + self.m)
        self._set_angular(model)
        self.Q = torch.block_diag(config.tensor("Q", n_dof), torch.eye(self.m, dtype=DTYPE) * config.phys_Q)
        self.R = config.tensor("R", n_dof)
        self._P0 = torch.block_diag(config.tensor("P0", n_dof), torch.eye(self.m, dtype=DTYPE) * config.phys_P0)
        self._q_speed = config.speed_tensor(n_dof)
        self.points = points if points is not None else make_sigma_points(config, self.n)
        if self.points.n != self.n:
            raise ConfigError(f"jukf: sigma points for {self.points.n} dimensions, the augmented state has {self.n}")
        self.mean_fn, self.residual_fn = make_space(config.wrap_angles, self.angular)
        self.x = torch.zeros(self.n, dtype=DTYPE)
        self.P = self._P0.clone()

    @property
    def phi(self) -> torch.Tensor:
        """The model's parameters `(10 nb + 3 n,)` at the estimate."""
        return self.params.phi(self.x[self.n_state :].unsqueeze(0))[0]

    def physical(self) -> dict[str, float]:
        """The adapted quantities' estimated values (kg, m, kg m^2, N m s/rad, ...)."""
        return self.params.physical(self.x[self.n_state :])

    def factors(self) -> dict[str, float]:
        """The adapted quantities' estimated factors on their identified values (1: unchanged)."""
        return dict(zip(self.params.names, torch.exp(self.x[self.n_state :]).tolist(), strict=True))

    def predict(self, z: torch.Tensor, P: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        k = self.n_state
        sigmas = self.points.sigma_points(z, P)  # (S, k + m)
        p = sigmas[:, k:]
        x = self.model.step_with_params(sigmas[:, :k], u.expand(sigmas.shape[0], -1), self.params.phi(p))
        propagated = torch.cat([x, p], dim=1)
        return unscented_transform(propagated, self.points.Wm, self.points.Wc, self.process_noise(z), self.mean_fn, self.residual_fn)

    def predict_many(self, z: torch.Tensor, P: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """`predict` of B posteriors at once, `(B, n), (B, n, n), (B, m) -> (B, n), (B, n, n)`: a lockstep batch's
        filters on one model (`tnctl.estimation.batch.UKFBatch`), all `B S` sigma points in one call of
        `step_with_params`. Each equals `predict` alone to the bit: the model and the factor map compute row by row,
        and the sigma points and the transform are the plain UKF's batched ones (tests/test_lockstep.py)."""
        k, b = self.n_state, z.shape[0]
        sigmas = self.points.sigma_points(z, P)  # (B, S, k + m)
        s = sigmas.shape[1]
        p = sigmas[..., k:]
        rows = b * s
        x = self.model.step_with_params(
            sigmas[..., :k].reshape(rows, k),
            u[:, None, :].expand(b, s, u.shape[-1]).reshape(rows, -1),
            self.params.phi(p.reshape(rows, -1)),
        )
        propagated = torch.cat([x.reshape(b, s, k), p], dim=-1)
        return unscented_transform(propagated, self.points.Wm, self.points.Wc, self.process_noise(z), self.mean_fn, self.residual_fn)
