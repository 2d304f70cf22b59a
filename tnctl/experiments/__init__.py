"""Runs from their settings: simulated episodes, estimation, closed loop, prediction tests, sweeps,
robustness and the paper's experiments; each writes what its command writes."""
