"""What a dataset's collection simulates (`CollectConfig`: the episode kinds, counts, lengths, noises, starts and
releases; validated), as `tnctl collect` takes it. The collection itself is `tnctl.learning.collection`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from tnctl.learning.data import check_split
from tnctl.sim.errors import ConfigError


@dataclass(frozen=True)
class CollectConfig:
    """What `tnctl collect` simulates.

    Attributes:
        n_open_loop: open-loop episodes (random torques, then free fall; `open_loop_pump` of them pumped).
        n_lqr: LQR episodes around upright.
        n_lqr_target: LQR episodes around random non-equilibrium targets (extends the paper).
        duration: episode length, s.
        train_seconds: the first `train_seconds` of each episode are the training split, the rest validation.
        dt: control period, s.
        meas_noise: std of the position measurement noise, rad (m on a slide); None: the sensors the plant's file
            declares, else `DEFAULT_MEAS_NOISE` (`PlantSpec.resolved_meas_noise`), as `tnctl collect` gives it.
        open_loop_angle: open-loop episodes start with angles uniform within +-this of upright, rad (pi:
            anywhere). Smaller values put unforced-by-feedback data near upright, where a closed loop's
            own data cannot tell the torque's effect from the state's (the LQR's torque follows the state).
        hold: (min, max) hold time of an open-loop torque level, s.
        release: (min, max) of the uniform release time of open-loop episodes, s (torque 0 after).
        open_loop_pump: the fraction of the open-loop episodes (the last ones) that swing instead: they start within
            0.3 rad of hanging at rest, and until their release an energy-pumping law on the hinge motors' joint
            velocities drives the mechanism's energy towards a random level 0.3 to 1.2 of the way from hanging's
            to upright's, with piecewise-constant torque noise of a third of the limits: data where a swing-up
            goes (docs/learning.md, "Swing data"). 0: none, the paper's recipe.
        lqr_torque_noise: std of the white noise added to the LQR torques, N m.
        lqr_r: the LQR's torque weight (its state weights are 10 per angle, 1 per velocity): larger is a
            gentler controller, whose torque follows the state less (identification data under
            feedback tell the torque's effect from the state's only by what the feedback does not explain).
        lqr_init_angle: LQR episodes start with positions uniform within +-this of the target, rad (m on a slide).
        lqr_init_speed: and velocities uniform within +-this, rad/s (m/s on a slide).
        fall_angle: a closed-loop episode whose position error exceeds this (rad; m on a slide) has fallen and is replaced.
        target_theta1_max: bound on |theta1| of random targets, rad.
        target_tip_max: bound on |theta1 + theta2| (absolute angle of link 2) of random targets, rad.
        target_torque_margin: random targets need holding torques within this fraction of the limits.
        max_redraws: give up after this many replacement rounds (a controller that keeps falling).
        slide_fraction: on a slide joint, open-loop starts, open-loop set points and random targets lie within
            this fraction of its range about the range's centre (of +-1 m where it has none).
        slide_omega: natural frequency of the PD that holds an actuated slide during open-loop episodes,
            rad/s (damping ratio 0.7, gains from the mass the slide moves): random forces on a cart would run
            it into its end stops within a second, so the cart follows random set points instead while the
            unactuated joints swing freely; after the release the set point is the centre.
    """

    n_open_loop: int = 200
    n_lqr: int = 150
    n_lqr_target: int = 100
    duration: float = 12.0
    train_seconds: float = 6.0
    dt: float = 0.01
    meas_noise: float | None = None
    open_loop_angle: float = math.pi
    hold: tuple[float, float] = (0.1, 0.5)
    release: tuple[float, float] = (2.0, 6.0)
    open_loop_pump: float = 0.0
    lqr_torque_noise: float = 0.3
    lqr_r: float = 1.0
    lqr_init_angle: float = 0.15
    lqr_init_speed: float = 0.3
    fall_angle: float = 0.6
    target_theta1_max: float = 1.0
    target_tip_max: float = 1.0
    target_torque_margin: float = 0.8
    max_redraws: int = 20
    slide_fraction: float = 0.5
    slide_omega: float = 5.0

    def __post_init__(self) -> None:
        for name in ("n_open_loop", "n_lqr", "n_lqr_target", "max_redraws"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 0:
                raise ConfigError(f"CollectConfig.{name} must be an integer >= 0, got {v!r}")
        if self.n_open_loop + self.n_lqr + self.n_lqr_target < 1:
            raise ConfigError(
                "collect needs at least one episode (CollectConfig.n_open_loop, CollectConfig.n_lqr, CollectConfig.n_lqr_target)"
            )
        if not (math.isfinite(self.dt) and self.dt > 0):
            raise ConfigError(f"CollectConfig.dt must be > 0 s, got {self.dt}")
        if not (math.isfinite(self.duration) and self.duration >= 2 * self.dt):
            raise ConfigError(f"CollectConfig.duration must hold at least two control periods of {self.dt} s, got {self.duration}")
        check_split(self.train_seconds, self.duration, self.dt, "CollectConfig.train_seconds")
        if not (math.isfinite(self.lqr_r) and self.lqr_r > 0):
            raise ConfigError(f"CollectConfig.lqr_r must be > 0, got {self.lqr_r}")
        if not (math.isfinite(self.open_loop_angle) and 0 < self.open_loop_angle <= math.pi):
            raise ConfigError(f"CollectConfig.open_loop_angle must be in (0, pi], got {self.open_loop_angle}")
        for name in ("meas_noise", "lqr_torque_noise", "lqr_init_angle", "lqr_init_speed"):
            if name == "meas_noise" and self.meas_noise is None:
                continue  # the plant's file decides, when the plant is known (`collect`)
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
                raise ConfigError(f"CollectConfig.{name} must be >= 0, got {getattr(self, name)}")
        if len(self.hold) != 2 or not 0 < self.hold[0] <= self.hold[1] < math.inf:
            raise ConfigError(f"CollectConfig.hold times must satisfy 0 < min <= max, got {list(self.hold)}")
        self._check_pump()
        if len(self.release) != 2 or not 0 <= self.release[0] <= self.release[1] < math.inf:
            raise ConfigError(f"CollectConfig.release times must satisfy 0 <= min <= max, got {list(self.release)}")
        if not (math.isfinite(self.fall_angle) and self.fall_angle > self.lqr_init_angle):
            raise ConfigError(f"CollectConfig.fall_angle must be above lqr_init_angle ({self.lqr_init_angle:g} rad), got {self.fall_angle}")
        if not (math.isfinite(self.slide_fraction) and 0 < self.slide_fraction <= 1):
            raise ConfigError(f"CollectConfig.slide_fraction must be in (0, 1], got {self.slide_fraction}")
        if not (math.isfinite(self.slide_omega) and self.slide_omega > 0):
            raise ConfigError(f"CollectConfig.slide_omega must be > 0 rad/s, got {self.slide_omega}")
        if not 0 < self.target_torque_margin <= 1:
            raise ConfigError(f"CollectConfig.target_torque_margin must be in (0, 1], got {self.target_torque_margin}")
        object.__setattr__(self, "hold", tuple(float(v) for v in self.hold))
        object.__setattr__(self, "release", tuple(float(v) for v in self.release))

    def _check_pump(self) -> None:
        if not (math.isfinite(self.open_loop_pump) and 0 <= self.open_loop_pump <= 1):
            raise ConfigError(f"CollectConfig.open_loop_pump must be a fraction in [0, 1], got {self.open_loop_pump}")
        if self.open_loop_pump > 0 and self.n_open_loop > 0 and self.n_pumped == 0:
            raise ConfigError(
                f"CollectConfig.open_loop_pump {self.open_loop_pump:g} of CollectConfig.n_open_loop {self.n_open_loop} open-loop "
                "episodes pumps none (it rounds to 0)"
            )

    @property
    def n_pumped(self) -> int:
        """How many open-loop episodes swing (`open_loop_pump` of them, rounded; the last ones)."""
        return round(self.open_loop_pump * self.n_open_loop)

    @property
    def n_steps(self) -> int:
        return round(self.duration / self.dt)

    @property
    def train_steps(self) -> int:
        return round(self.train_seconds / self.dt)
