"""How a closed-loop episode is judged: the success rule, the episode cost and the `tnctl control --json`
metrics (docs/control.md lists the keys)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tnctl.control.controllers import TIMING_PARTS, ControlTrace
from tnctl.control.swingup import SwingLead
from tnctl.sim.conventions import CONTROL_PERIOD, state_error
from tnctl.sim.episode import Episode
from tnctl.sim.errors import ConfigError
from tnctl.sim.lqr import diagonal_weights
from tnctl.sim.mechanism import Mechanism
from tnctl.sim.plant import OK

_STEP, _STEP_CPU = TIMING_PARTS.index("step"), TIMING_PARTS.index("step_cpu")


@dataclass(frozen=True)
class MetricsConfig:
    """How an episode is judged.

    Attributes:
        angle_tol: success: |angle error| <= this for the last `hold_s`, rad (hinges).
        velocity_tol: success: |velocity| error <= this for the last `hold_s`, rad/s on a hinge, m/s on a slide
            (0.1 m/s: a cart crawling at it has moved 0.1 m in the hold window, about the length tolerance).
        length_tol: success: |position error| of a slide <= this for the last `hold_s`, m. 0.05 m: a cart on
            a 2 m track within a few percent of it; an angle tolerance means nothing on a length.
        hold_s: length of the final window that must stay within tolerance, s.
        q: state weights of the episode cost (the MPC's and LQR's default Q): 2n, or one per position
            and one per velocity (repeated over the joints, `tnctl.sim.lqr.LQRConfig.weights`).
        r: torque weights of the episode cost on `u - u_ss` (the default R): m, or one (repeated).
    """

    angle_tol: float = 0.05
    velocity_tol: float = 0.1
    hold_s: float = 1.0
    q: tuple[float, ...] = (10.0, 1.0)
    r: tuple[float, ...] = (1.0,)
    # Last, so that positional construction stays as it was.
    length_tol: float = 0.05

    def __post_init__(self) -> None:
        if not (self.angle_tol > 0 and self.velocity_tol > 0 and self.hold_s > 0 and self.length_tol > 0):
            raise ConfigError("MetricsConfig tolerances and hold_s must be > 0")
        if not self.q or not self.r or min(self.q) < 0 or min(self.r) < 0:
            raise ConfigError("MetricsConfig.q and r need weights >= 0")

    def position_tols(self, angular: tuple[bool, ...]) -> np.ndarray:
        """Per joint `(n,)`: `angle_tol` on a hinge, `length_tol` on a slide."""
        return np.where(np.asarray(angular, dtype=bool), self.angle_tol, self.length_tol)

    def band(self, angular: tuple[bool, ...] | None = None) -> str:
        """The success band in words (the slides' part only where the mechanism has any)."""
        pos = f"|angle error| <= {self.angle_tol:g} rad"
        if angular is not None and not all(angular):
            pos = (pos + f", |slide error| <= {self.length_tol:g} m") if any(angular) else f"|slide error| <= {self.length_tol:g} m"
        units = "rad/s" if angular is None or all(angular) else ("m/s" if not any(angular) else "rad/s or m/s")
        return f"{pos} and |velocity| <= {self.velocity_tol:g} {units}"

    def weights(self, n: int, m: int) -> tuple[np.ndarray, np.ndarray]:
        """The diagonals of Q `(2n,)` and R `(m,)` (`tnctl.sim.lqr.diagonal_weights`)."""
        return diagonal_weights(self.q, self.r, n, m, "MetricsConfig")


def episode_cost(
    ep: Episode,
    target_x: np.ndarray,
    u_ss: np.ndarray,
    config: MetricsConfig = MetricsConfig(),
    angular: tuple[bool, ...] | None = None,
) -> float:
    """`sum_k e_k' Q e_k + (u_k - u_ss)' R (u_k - u_ss)` over the episode's control steps (true state, applied torque;
    `angular`: which positions wrap, None every one)."""
    e = state_error(ep.true_state[: len(ep.torque)], target_x, angular)
    du = ep.torque - u_ss
    q, r = config.weights(e.shape[1] // 2, du.shape[1])
    return float(np.sum(e * e * q) + np.sum(du * du * r))


def in_band(error: np.ndarray, mechanism: Mechanism, config: MetricsConfig = MetricsConfig()) -> np.ndarray:
    """Which states are inside the success band, from their errors to the target `(T, 2n)` -> `(T,)` bool."""
    n = mechanism.n
    tols = config.position_tols(mechanism.angular)
    return np.all(np.abs(error[:, :n]) <= tols, axis=1) & np.all(np.abs(error[:, n:]) <= config.velocity_tol, axis=1)


def control_metrics(
    ep: Episode,
    trace: ControlTrace,
    target_x: np.ndarray,
    u_ss: np.ndarray,
    mechanism: Mechanism,
    config: MetricsConfig = MetricsConfig(),
) -> dict:
    """The `tnctl control --json` numbers of one episode (docs/control.md lists the keys)."""
    dt = float(ep.time[1] - ep.time[0]) if len(ep.time) > 1 else CONTROL_PERIOD
    n = mechanism.n
    joints = mechanism.joint_names
    angular = mechanism.angular
    e = state_error(ep.true_state, target_x, angular)
    inside = in_band(e, mechanism, config)
    hold = round(config.hold_s / dt)
    success = bool(ep.status == OK and len(inside) > hold and inside[-(hold + 1) :].all())
    outside = np.flatnonzero(~inside)
    settle = None if not inside[-1] else (0.0 if len(outside) == 0 else float(ep.time[outside[-1] + 1]))
    reason = None if success else failure_reason(ep, settle, config, angular)
    window = e[-(hold + 1) :]
    lo, hi = mechanism.torque_min, mechanism.torque_max
    sat = np.any((ep.torque <= lo + 1e-9) | (ep.torque >= hi - 1e-9), axis=1) if len(ep.torque) else np.zeros(0, bool)
    arr = trace.arrays()
    timing = arr["timing"] * 1e3
    answered = trace.steps(dt)  # the steps the controller answered: all but those a served plant skipped
    est_err = state_error(arr["estimate"][:, : 2 * n], target_x, angular) - state_error(ep.true_state[answered], target_x, angular)
    commanded = np.delete(ep.commanded, ep.skipped, axis=0)  # a skipped step commanded nothing (NaN)
    out = {
        "success": success,
        "failure_reason": reason,
        "status": ep.status,
        "settle_time_s": settle,
        "final_error": dict(zip(joints, e[-1, :n].tolist(), strict=True)),
        "steady_offset": dict(zip(joints, window[:, :n].mean(axis=0).tolist(), strict=True)),
        # A diverged episode has no cost to compare: its few steps must not read as the cheapest row.
        "cost": episode_cost(ep, target_x, u_ss, config, angular) if ep.status == OK else None,
        "torque_saturation_fraction": float(sat.mean()) if len(sat) else 0.0,
        "max_abs_torque": dict(zip(mechanism.actuator_names, np.abs(commanded).max(axis=0, initial=0.0).tolist(), strict=True)),
        "torques_within_limits": bool(np.all(commanded >= lo - 1e-12) and np.all(commanded <= hi + 1e-12)),
        "fallbacks": int(arr["fallback"].sum()) if "fallback" in arr else 0,
        "step_ms_median": float(np.median(timing[:, _STEP])) if len(timing) else 0.0,
        "step_ms_p95": float(np.percentile(timing[:, _STEP], 95)) if len(timing) else 0.0,
        "step_cpu_ms_median": float(np.median(timing[:, _STEP_CPU])) if len(timing) else 0.0,
        "step_cpu_ms_p95": float(np.percentile(timing[:, _STEP_CPU], 95)) if len(timing) else 0.0,
        "timing_ms_median": {p: float(np.median(timing[:, i])) for i, p in enumerate(TIMING_PARTS)} if len(timing) else {},
        "estimate_bias": dict(zip(mechanism.state_fields, est_err[-(hold + 1) :].mean(axis=0).tolist(), strict=True)),
        "duration_s": float(ep.time[-1]),
        "steps": len(ep.torque),
        "events": [{"time": t, "event": s} for t, s in ep.events],
    }
    if arr["estimate"].shape[1] > 2 * n:  # a joint estimator: how far the adapted head moved, and that it stayed finite
        psi = arr["estimate"][:, 2 * n :]
        change = np.linalg.norm(psi - psi[0], axis=1)
        out["psi"] = {
            "n": int(psi.shape[1]),
            "finite": bool(np.all(np.isfinite(psi))),
            "max_abs": float(np.abs(psi).max()),
            "change_norm_final": float(change[-1]),
            "change_norm_max": float(change.max()),
        }
    if "iterations" in arr:
        out["mpc"] = {
            "iterations_mean": float(arr["iterations"].mean()),
            "qp_iterations_mean": float(arr["qp_iterations"].mean()),
            "qp_iterations_max": int(arr["qp_iterations"].max()),
            "qp_unconverged": int((~arr["qp_converged"]).sum()),
        }
    return out


def failure_reason(
    ep: Episode, settle: float | None, config: MetricsConfig = MetricsConfig(), angular: tuple[bool, ...] | None = None
) -> str:
    """Why an episode is not a success, in words (the success rule: `MetricsConfig`; `angular` as `Mechanism.angular`)."""
    band = config.band(angular)
    if ep.status != OK:
        t, what = next(((t, e) for t, e in ep.events if e.startswith("diverged")), (float(ep.time[-1]), "diverged"))
        return f"{what} at {t:.2f} s"
    if ep.time[-1] <= config.hold_s + 1e-9:
        return f"the episode ({ep.time[-1]:g} s) is not longer than the last {config.hold_s:g} s that success needs inside the band"
    if settle is None:
        return f"outside the band ({band}) at the end"
    return f"inside the band only from {settle:.2f} s; success needs the last {config.hold_s:g} s inside it ({band})"


def success_window(duration: float, config: MetricsConfig = MetricsConfig()) -> str | None:
    """A note if an episode of `duration` s cannot be judged a success at all, else None."""
    if duration <= config.hold_s + 1e-9:
        return (
            f"an episode of {duration:g} s cannot succeed: success needs the state inside the band for the last "
            f"{config.hold_s:g} s of a longer episode"
        )
    return None


def swingup_metrics(
    ep: Episode, lead: SwingLead, target_x: np.ndarray, mechanism: Mechanism, config: MetricsConfig = MetricsConfig()
) -> dict:
    """What a swing-up episode adds to the metrics (`metrics["swingup"]`, docs/control.md): the plan (its length, the
    planner's iterations and wall time), when the MPC took over, and the swing-up time: the first time the plant was
    inside the success band."""
    inside = in_band(state_error(ep.true_state, target_x, mechanism.angular), mechanism, config)
    plan = lead.plan
    return {
        "swingup_time_s": float(ep.time[int(np.argmax(inside))]) if inside.any() else None,
        "handover_s": lead.handover,
        "plan_s": plan.steps * (float(ep.time[1] - ep.time[0]) if len(ep.time) > 1 else CONTROL_PERIOD),
        "plan_iterations": plan.iterations,
        "plan_converged": plan.converged,
        "planning_wall_s": plan.seconds,
        "max_speed": dict(zip(mechanism.joint_names, np.abs(ep.true_state[:, mechanism.n :]).max(axis=0).tolist(), strict=True)),
    }
