"""One module per `tnctl` subcommand (`tnctl.cli.commands.<name>`, exposing `register(subparsers)`).

`COMMANDS` lists them with their one-line help: the CLI shows the list without importing them, and
imports only the module of the command being run (torch, MuJoCo and rerun take seconds to load).
"""

COMMANDS: dict[str, str] = {
    "params": "show, export or check the effective plant parameters",
    "simulate": "run one headless episode on the MuJoCo plant",
    "control": "run the closed loop: plant -> noisy positions -> estimator -> MPC -> plant",
    "estimate": "compare the UKF and EKF (and jUKF) on one MuJoCo episode against the true state",
    "collect": "simulate the identification dataset (arrays + meta.json) for training and evaluation",
    "train": "train a Tustin-Net (or a baseline) on a dataset's training split",
    "evaluate": "free-fall and closed-loop prediction tests of a model on a dataset's validation split",
    "tune-estimator": "learn the estimator's noises and sigma points by gradient on a dataset (an --estimator-config file)",
    "sweep": "run a grid or random sample of closed-loop episodes into a resumable CSV",
    "robustness": "robustness score: success over 1-D grids of mass, damping, CoM, noise, delay",
    "plant": "serve a MuJoCo plant over TCP at real time, for tnctl control --plant tcp://HOST:PORT",
    "experiment": "reproduce the paper's experiments: metrics.json, report.md, figures, recordings",
}
