"""The training curve as a recording: the loss, the validation loss and the validation RMSE on the timeline
`iteration` (docs/recordings.md, "train")."""

from __future__ import annotations

import numpy as np

from tnctl.learning.training import TrainResult


def log_curve(path: str, result: TrainResult, *, properties: dict | None = None) -> None:
    """Training and validation loss and the validation RMSE over the iterations."""
    import rerun as rr
    import rerun.blueprint as rrb

    from tnctl.viz.recording import Recording

    hist = [h for h in result.history if "val_loss" in h]
    blueprint = rrb.Blueprint(
        rrb.Vertical(
            rrb.TimeSeriesView(name="loss (paper)", origin="/train", contents=["+ /train/loss", "+ /train/val_loss"]),
            rrb.TimeSeriesView(name="validation RMSE (rad)", origin="/train/val_rmse"),
        )
    )
    with Recording(path, blueprint, properties=properties) as rec:
        it = np.array([h["iteration"] for h in hist], dtype=np.int64)
        for key, entity in (("train_loss", "/train/loss"), ("val_loss", "/train/val_loss"), ("val_rmse", "/train/val_rmse")):
            vals = np.array([h.get(key, np.nan) for h in hist], dtype=float)
            rec.rec.log(entity, rr.SeriesLines(names=key), static=True)
            rec.rec.send_columns(entity, indexes=[rr.TimeColumn("iteration", sequence=it)], columns=rr.Scalars.columns(scalars=vals))
