"""What several commands share: option groups, the conversion of options into configs, the guards
that refuse bad input up front (sizes, output folders), and progress reporting."""

from __future__ import annotations

import argparse
import math
import os
import re
import sys
import time
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
from tqdm import tqdm

from sim.conventions import STATE_FIELDS
from sim.errors import ConfigError
from sim.model import ModelSpec
from sim.plant import PlantConfig, check_initial_state


class Parser(argparse.ArgumentParser):
    """argparse, except that an option value may start with a minus: `--q -1,10,1,1`, `--lr -1e-3`.

    argparse takes any argument that starts with `-` and does not look like a plain negative number
    for an option, so a list or an exponent with a leading minus never reached the command's own
    check. No tnctl option starts with a digit, so nothing else is lost.
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._negative_number_matcher = re.compile(r"^-(\.?\d|inf$|nan$)", re.IGNORECASE)


def name_fields(p: argparse.ArgumentParser, fields: dict[str, str]) -> None:
    """Declare which option feeds which config field (`{"PlantConfig.meas_noise_std": "--meas-noise"}`),
    so that an error a config raises names the option the user typed (`tnctl.cli.main`)."""
    p.set_defaults(field_flags={**(p.get_default("field_flags") or {}), **fields})


def flag_message(message: str, field_flags: dict[str, str]) -> str:
    """`message` with each config field it names replaced by its option, the field kept in brackets."""
    named = []
    for field_name, flag in sorted(field_flags.items(), key=lambda kv: -len(kv[0])):
        pattern = rf"\b{re.escape(field_name)}\b"
        if re.search(pattern, message):
            message = re.sub(pattern, flag, message)
            named.append(field_name)
    return f"{message} ({', '.join(named)})" if named else message


def parse_state(text: str, what: str = "--init") -> np.ndarray:
    """`theta1=0.1,theta2=-0.1` (named fields, any order; unnamed ones 0) into `[theta1, theta2, omega1, omega2]`."""
    x = np.zeros(4)
    if not text.strip():
        return x
    seen = set()
    for part in text.split(","):
        name, sep, val = part.partition("=")
        name = name.strip()
        if not sep:
            raise ConfigError(f"{what} {text!r}: expected NAME=VALUE pairs, e.g. theta1=0.1,theta2=-0.1")
        if name not in STATE_FIELDS:
            raise ConfigError(f"{what} {text!r}: unknown field {name!r}; valid fields: {', '.join(STATE_FIELDS)}")
        if name in seen:
            raise ConfigError(f"{what} {text!r}: field {name!r} given twice")
        try:
            value = float(val)
        except ValueError:
            raise ConfigError(f"{what} {text!r}: {name}={val.strip()!r} is not a number") from None
        if not np.isfinite(value):
            raise ConfigError(f"{what} {text!r}: {name} must be finite")
        x[STATE_FIELDS.index(name)] = value
        seen.add(name)
    return x


# -- option groups ------------------------------------------------------------------------------------
def add_plant_args(p: argparse.ArgumentParser, noise: bool = True) -> None:
    g = p.add_argument_group("plant")
    g.add_argument(
        "--params", default="nominal", metavar="NAME|PATH", help="parameter set: a name in assets/params/ or an XML file (default: nominal)"
    )
    g.add_argument(
        "--set", dest="sets", action="append", default=[], metavar="KIND/NAME/ATTR=VALUE",
        help="override one attribute after the parameter set, e.g. joint/shoulder/damping=0.01, body/link2/mass=0.3, "
        "actuator/elbow/ctrlrange='-1 1' (repeatable, applied in order)",
    )  # fmt: skip
    if noise:
        g.add_argument(
            "--meas-noise", type=float, default=0.002, metavar="RAD", help="std of the angle measurement noise (default 0.002 rad)"
        )
        g.add_argument(
            "--torque-noise", type=float, default=0.0, metavar="NM", help="std of noise added to the commanded torque (default 0)"
        )
        g.add_argument("--delay", type=float, default=0.0, metavar="S", help="actuation delay, s, whole 1 ms physics steps (default 0)")
        name_fields(
            p,
            {
                "PlantConfig.meas_noise_std": "--meas-noise",
                "PlantConfig.torque_noise_std": "--torque-noise",
                "PlantConfig.delay": "--delay",
            },
        )


def add_seed_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seed", type=int, default=0, help="seed of every random draw of the run (default 0)")


def add_force_arg(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument("--force", action="store_true", help=f"replace an existing {what} (without it, an existing one is refused)")


def model_spec(args: argparse.Namespace) -> ModelSpec:
    return ModelSpec(params=args.params, sets=tuple(args.sets))


def plant_config(args: argparse.Namespace) -> PlantConfig:
    return PlantConfig(meas_noise_std=args.meas_noise, torque_noise_std=args.torque_noise, delay=args.delay)


def parse_init(text: str) -> np.ndarray:
    """`--init theta1=..,theta2=..,omega1=..,omega2=..`, refused (one line) where no episode can start."""
    return check_initial_state(parse_state(text, "--init"), PlantConfig().max_speed, "--init")


def parse_target(text: str) -> tuple[float, float]:
    """`--target theta1=..,theta2=..` (default upright): angles only, since targets are held at rest."""
    target = parse_state(text, "--target")
    if np.any(target[2:] != 0):
        raise ConfigError("--target names angles only (theta1, theta2): targets are held at rest")
    return float(target[0]), float(target[1])


def positive(name: str, value: float) -> float:
    if not np.isfinite(value) or value <= 0:
        raise ConfigError(f"{name} must be > 0, got {value}")
    return value


def parse_floats(text: str, what: str, n: int | None = None) -> tuple[float, ...]:
    """`1,2.5,-3` -> (1.0, 2.5, -3.0); with `n`, exactly that many."""
    try:
        vals = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise ConfigError(f"{what} {text!r}: expected comma-separated numbers") from None
    if n is not None and len(vals) != n:
        raise ConfigError(f"{what} {text!r}: expected {n} comma-separated numbers, got {len(vals)}")
    return vals


# -- guards -------------------------------------------------------------------------------------------
def memory_budget() -> int:
    """Bytes a run may plan to hold: half of the memory the system reports available (all of it is not ours)."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024 // 2
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE") // 2
    except (ValueError, OSError, AttributeError):
        return 4 << 30


def check_fits(count: float, bytes_each: int, what: str, unit: str) -> int:
    """Refuse (one line, with the limit) a size whose arrays cannot fit in memory; returns `count` as an int.

    Args:
        count: how many `unit`s the run would hold (control steps, episodes, ...).
        bytes_each: what one of them costs, bytes (the command's own estimate, generous).
        what: the option, e.g. "--duration 1e9".
        unit: what is counted, e.g. "control steps".
    """
    limit = memory_budget() // bytes_each
    if not math.isfinite(count) or count > limit:
        need = count * bytes_each if math.isfinite(count) else math.inf
        raise ConfigError(
            f"{what} needs {count:.3g} {unit} (about {_bytes(need)}); this machine holds at most {limit:.3g} ({_bytes(limit * bytes_each)})"
        )
    return int(count)


def _bytes(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB"):
        if n < 1024 or unit == "PiB":
            return f"{n:.3g} {unit}"
        n /= 1024
    return f"{n:.3g} EiB"


def check_duration(duration: float, dt: float, bytes_per_step: int, what: str = "--duration") -> int:
    """A duration > 0 whose control steps fit in memory; returns the number of steps."""
    positive(what, duration)
    return check_fits(round(duration / dt), bytes_per_step, f"{what} {duration:g}", "control steps")


def check_new_folder(path: str | Path, what: str, force: bool, marker: str | None = None) -> Path:
    """Refuse to replace an existing non-empty folder unless `force`; never a shipped asset through a default.

    Args:
        path: the folder the command will write (replace) as a whole.
        what: "model folder", "dataset folder", ...
        force: the user passed `--force`.
        marker: the file that marks an earlier output of the same kind (else any non-empty folder counts).
    """
    from sim.overrides import ASSETS

    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ConfigError(f"{what} {str(path)!r} exists and is not a folder")
    if path.is_dir() and any(path.iterdir()) and not force:
        kind = f"holds a {what.split()[0]}" if marker and (path / marker).is_file() else "is not empty"
        shipped = " (a shipped asset of tnctl)" if _inside(path, ASSETS) else ""
        raise ConfigError(f"{what} {str(path)!r}{shipped} {kind}; pass --force to replace it")
    return path


def _inside(path: Path, folder: Path) -> bool:
    try:
        path.resolve().relative_to(folder.resolve())
        return True
    except ValueError:
        return False


# -- progress ------------------------------------------------------------------------------------------
#: Seconds between progress lines when stderr is not a terminal (a log file, CI); `TNCTL_PROGRESS_SECONDS` overrides.
PROGRESS_SECONDS = 5.0


class Progress:
    """Progress of long work on stderr: a tqdm bar on a terminal, else a line every few seconds.

    In a log the bar would be invisible (tqdm stays silent off a terminal) and the run silent for
    minutes; a line per `PROGRESS_SECONDS` says how far it is, how long it has run and about how
    long it has left. `note` prints a line at once (the start of a stage).

    Args:
        total: units of work in all.
        desc: what is running ("train tn", "sweep", ...).
        unit: what a unit is ("step", "episode", ...).
    """

    def __init__(self, total: int, desc: str, unit: str = "step") -> None:
        self.total, self.desc, self.unit = max(int(total), 0), desc, unit
        self.n = 0
        self.postfix: dict[str, str] = {}
        self._tty = sys.stderr.isatty()
        self._bar = tqdm(total=self.total, desc=desc, unit=unit, file=sys.stderr, leave=False, dynamic_ncols=True) if self._tty else None
        self._every = float(os.environ.get("TNCTL_PROGRESS_SECONDS", PROGRESS_SECONDS))
        self._t0 = self._last = time.monotonic()
        self._said: tuple[int, dict[str, str]] = (-1, {})

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        if self._bar is not None:
            self._bar.close()
        elif exc_type is None and self._last > self._t0 and self._said != (self.n, self.postfix):
            self._line()  # a log that had progress lines gets the last one too

    def update(self, n: int = 1) -> None:
        self.n += n
        if self._bar is not None:
            self._bar.update(n)
        elif time.monotonic() - self._last >= self._every:
            self._line()

    def set_postfix(self, values: dict[str, Any], refresh: bool = False) -> None:
        self.postfix = {k: str(v) for k, v in values.items()}
        if self._bar is not None:
            self._bar.set_postfix(self.postfix, refresh=refresh)

    def note(self, text: str) -> None:
        """One line now (a stage starting), on a terminal above the bar."""
        if self._bar is not None:
            self._bar.write(f"{self.desc}: {text}", file=sys.stderr)
        else:
            print(f"{self.desc}: {text}", file=sys.stderr, flush=True)
            self._last = max(self._last, self._t0 + 1e-9)  # the log has lines of this run: end it with a last one

    def _line(self) -> None:
        now = time.monotonic()
        self._last = now
        elapsed = now - self._t0
        frac = self.n / self.total if self.total else 1.0
        left = f", about {elapsed * (1 - frac) / frac:.0f} s left" if 0 < frac < 1 else ""
        self._said = (self.n, dict(self.postfix))
        extra = "".join(f", {k} {v}" for k, v in self.postfix.items())
        print(
            f"{self.desc}: {self.n}/{self.total} {self.unit}s ({100 * frac:.0f}%), {elapsed:.0f} s{left}{extra}",
            file=sys.stderr,
            flush=True,
        )
