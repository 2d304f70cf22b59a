"""The one Jacobian of a batched step `step(x (B, d), u (B, m)) -> (B, d)`: every linearisation in tnctl uses it.

Three ways, one choice (`jacobian_method`):

- "analytic": the model's own `step_jacobian(x, u) -> (f, df/dx)` (the Tustin-Net's forward mode written out, the
  rigid-body model's, the residual model's);
- "autograd": one batched forward of `d` copies of each state and one backward with the identity (row i of a batch
  feeds only output row i);
- "fd": central differences, every perturbed point in one batched model call (the MuJoCo step, which has no graph).

Measured on the shipped Tustin-Net, one thread (`tools/bench_jacobian.py`, docs/benchmarks.md "Jacobians"): central
differences cost 0.90-1.05x the written-out forward mode at batch 1 and 9, autograd with the identity 1.2-2.3x,
`torch.func.vmap(jacfwd)` 9-21x and `vmap(jacrev)` 3.4-6.7x; so `torch.func` replaces neither.

The MPC's sensitivities of a whole horizon (`tnctl.control.mpc`) are a rollout of perturbed plans, not a one-step
Jacobian, and stay there.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch

from tnctl.sim.errors import ConfigError

Step = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
#: The ways `step_jacobian` computes a Jacobian; "auto" picks the model's own, else autograd, else differences.
JACOBIAN_METHODS = ("auto", "analytic", "autograd", "fd")


def central_differences(
    step: Step, x: torch.Tensor, u: torch.Tensor, eps: float | torch.Tensor, *, wrt_u: bool = False, center: bool = False
) -> tuple[torch.Tensor | None, torch.Tensor, torch.Tensor | None]:
    """Central differences of `step` at `x` `(B, d)`, `u` `(B, m)` in one model call.

    Args:
        eps: the step, a float or one per perturbed coordinate `(D,)` (D = d, or d + m with `wrt_u`).
        wrt_u: also differentiate in `u`.
        center: also return `step(x, u)` (one more row per state).

    Returns:
        `f (B, d)` (None without `center`), `df/dx (B, d, d)`, `df/du (B, d, m)` (None without `wrt_u`). The model sees
        the rows `[x (if center); x + eps_k e_k for each k; x - eps_k e_k for each k]`, each a block of B.
    """
    b, d = x.shape
    m = u.shape[1]
    big = d + m if wrt_u else d
    h = torch.as_tensor(eps, dtype=x.dtype).expand(big)
    basis = torch.diag(h)[:, None]  # (D, 1, D): row k is eps_k e_k, broadcast over the batch
    zx, zu = basis[..., :d], (basis[..., d:] if wrt_u else None)
    xs = [x[None] + zx, x[None] - zx]
    us = [u[None] + zu, u[None] - zu] if zu is not None else [u[None].expand(big, b, m)] * 2
    if center:
        xs, us = [x[None], *xs], [u[None], *us]
    out = step(torch.cat(xs).reshape(-1, d), torch.cat(us).reshape(-1, m)).reshape(-1, b, d)
    first = 1 if center else 0
    plus, minus = out[first : first + big], out[first + big :]
    jac = ((plus - minus) / (2.0 * h[:, None, None])).permute(1, 2, 0)  # (B, d, D)
    return (out[0] if center else None), jac[..., :d], (jac[..., d:] if wrt_u else None)


def autograd_jacobian(step: Step, x: torch.Tensor, u: torch.Tensor, *, create_graph: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """`f (B, d)` and `df/dx (B, d, d)` by one forward of `d` copies of each state and one backward with the identity.

    `create_graph`: keep the Jacobian differentiable (and, if `x` requires grad, its dependence on `x`); else both
    results are detached.
    """
    b, d = x.shape
    keep = create_graph and x.requires_grad
    with torch.enable_grad():
        xb = x[:, None].expand(b, d, d).reshape(b * d, d)
        xb = xb.clone() if keep else xb.detach().clone().requires_grad_(True)
        out = step(xb, u.repeat_interleave(d, 0))
        eye = torch.eye(d, dtype=x.dtype).repeat(b, 1)
        (jac,) = torch.autograd.grad(out, xb, grad_outputs=eye, create_graph=create_graph)
    fx = out.reshape(b, d, d)[:, 0]
    return (fx if create_graph else fx.detach()), jac.reshape(b, d, d)


def differentiable(dynamics: Any, n_state: int, n_u: int, dtype: torch.dtype = torch.float64) -> bool:
    """Whether `dynamics.step` on `(1, n_state), (1, n_u)` zeros carries a graph back to the state."""
    x = torch.zeros(1, n_state, dtype=dtype, requires_grad=True)
    with torch.enable_grad():
        out = dynamics.step(x, torch.zeros(1, n_u, dtype=dtype))
    return bool(out.requires_grad)


def jacobian_method(dynamics: Any, requested: str, n_state: int, n_u: int, graph_of: Any = None, name: str | None = None) -> str:
    """The method `step_jacobian` uses on `dynamics` for a `requested` one of `JACOBIAN_METHODS`.

    `graph_of`: the model whose differentiability decides "auto" and "autograd" (default `dynamics`; a wrapper such
    as the disturbance state's asks its inner model); `name`: the model's name in messages (default its class's).
    Raises ConfigError for a method the model cannot serve.
    """
    if requested not in JACOBIAN_METHODS:
        raise ConfigError(f"unknown Jacobian method {requested!r}; valid: {', '.join(JACOBIAN_METHODS)}")
    own = callable(getattr(dynamics, "step_jacobian", None))
    name = name or type(dynamics).__name__
    if requested == "analytic" and not own:
        raise ConfigError(f"EstimatorConfig.jacobian 'analytic': the model {name} has no step_jacobian; use 'autograd' or 'fd'")
    if requested == "auto" and own:
        return "analytic"
    if requested in ("analytic", "fd"):
        return requested
    ok = differentiable(dynamics if graph_of is None else graph_of, n_state, n_u)
    if requested == "autograd" and not ok:
        raise ConfigError(f"EstimatorConfig.jacobian 'autograd': the model {name} is not differentiable; use 'fd'")
    return "autograd" if ok else "fd"


def step_jacobian(
    dynamics: Any, x: torch.Tensor, u: torch.Tensor, method: str, *, fd_step: float = 1e-6, create_graph: bool = False
) -> tuple[torch.Tensor, torch.Tensor]:
    """`f (B, d)` and `df/dx (B, d, d)` of `dynamics.step` at `x` `(B, d)`, `u` `(B, m)` by a method of
    `jacobian_method` ("analytic", "autograd" or "fd"; the differences' step is `fd_step * max(|x_k|, 1)` per entry,
    the batch's largest)."""
    if method == "analytic":
        out: tuple[torch.Tensor, torch.Tensor] = dynamics.step_jacobian(x, u)
        return out
    if method == "autograd":
        return autograd_jacobian(dynamics.step, x, u, create_graph=create_graph)
    h = fd_step * torch.clamp(x.detach().abs().amax(0), min=1.0)
    fx, jac, _ = central_differences(dynamics.step, x, u, h, center=True)
    assert fx is not None
    return fx, jac
