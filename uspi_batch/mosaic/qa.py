"""The per-frame QA ledger (``X.frames.csv``) that every stage of the mosaic writes into.

One row per frame of the sensor, in time order (the row index is the stage arrays' index).
A stage that cannot use a frame gives it a skip `reason` (the first reason given wins); a
frame with no reason at the end is ``accepted``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pandas as pd
from numpy.typing import NDArray

# Skip reasons written to the QA CSV.
SK_NO_TELEMETRY = "no_telemetry"
SK_TELEMETRY_GAP = "telemetry_gap"
SK_NO_ATTITUDE = "no_attitude"
SK_NO_CAMERA = "no_camera"
SK_ABOVE_HORIZON = "above_horizon"
SK_NO_INTERSECTION = "no_intersection"
SK_TOO_LARGE = "footprint_too_large"
SK_UNREADABLE = "unreadable_image"
SK_LOW_COVERAGE = "low_new_coverage"
SK_NOT_SELECTED = "not_selected"


class FrameTable:
    """The QA table under construction: columns set per stage, skip reasons per row."""

    def __init__(self, frames: pd.DataFrame) -> None:
        t_ns = frames["t_ns"].to_numpy(np.int64)
        self.df = pd.DataFrame(
            {
                "frame": frames["frame"].to_numpy(np.int64),
                "t_ns": t_ns,
                "time_s": t_ns / 1e9,
                "file": frames["file"].astype(str).to_numpy(),
                "status": "skipped",
                "reason": "",
                "new_coverage_fraction": np.nan,
                "clipped": False,
                "plane": "",
                # The frame's final refinement (refined when its final mapping comes from
                # the images); the sequential pass's own outcome in sequential_status.
                "refinement_status": "",
                "refinement_model": "",
                "sequential_status": "",
                "inliers": 0,
                "residual_px": np.nan,
                "corner_shift_m": np.nan,
                "shift_bound_m": np.nan,
                "adjustment": "",
                "footprint_wkt": "",
                "gsd_m": np.nan,
                "gain": np.nan,
                # Where the final pose comes from (telemetry | sfm) and the SfM outcome.
                "poses": "",
                "sfm_status": "",
            }
        )
        self.reason = np.full(len(frames), "", dtype=object)

    def __len__(self) -> int:
        return len(self.reason)

    def skip(self, rows: Any, reason: str | NDArray[np.object_]) -> None:
        """Give `rows` (indices or a boolean mask) a skip reason, unless they already have one."""
        mask = np.zeros(len(self), bool)
        mask[rows] = True
        new = np.broadcast_to(np.asarray(reason, dtype=object), mask.shape)
        take = mask & (self.reason == "") & (new != "")
        self.reason[take] = new[take]

    def usable(self) -> NDArray[np.intp]:
        """Rows with no skip reason so far."""
        return np.flatnonzero(self.reason == "")

    def set(self, rows: Any, **columns: Any) -> None:
        """Set QA columns on `rows` (scalars or one value per row)."""
        for name, value in columns.items():
            self.df.loc[rows, name] = value

    def skip_counts(self) -> dict[str, int]:
        """Number of frames per skip reason."""
        r = self.reason[self.reason != ""]
        return {str(k): int(v) for k, v in pd.Series(r).value_counts().items()}

    def final(self, accepted: list[int]) -> pd.DataFrame:
        """The finished table: `accepted` rows marked, reasons written."""
        self.df.loc[accepted, "status"] = "accepted"
        self.df["reason"] = self.reason
        return self.df
