"""The mosaic step's chain of stages, written once: ``build_mosaic(ws, out, options)``.

select (`select`) -> project onto the ground in the output CRS (`project`; with a DEM the
frames are first corrected onto it, `terrain`) -> new-coverage
filter (`select`) -> poses from the images where ``--poses`` asks (`sfm`; the frames then
corrected onto the points' surface, `terrain`) -> sequential keyframe refinement (`refine`) -> global least-squares
adjustment (`adjust`) -> canvas (`canvas`) -> seams, gains and tiled blending (`blend`) ->
COG GeoTIFF + web products + QA table (`write`).

A frame that cannot be used is skipped with a reason in ``X.frames.csv``; when nothing usable
remains the step raises `MosaicError` (exit 3) and writes nothing.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import shapely
from numpy.typing import NDArray
from shapely.geometry import Polygon

from uspi_batch import __version__
from uspi_batch.io.dem import open_dem
from uspi_batch.log import take_warnings, warn
from uspi_batch.mosaic.adjust import ADJ_ADJUSTED, ADJ_SEQUENTIAL, adjust_frames
from uspi_batch.mosaic.blend import blend_tiles, plan_blend
from uspi_batch.mosaic.canvas import Canvas, make_canvas
from uspi_batch.mosaic.frames import FrameCache, open_flight, undistorted_loader
from uspi_batch.mosaic.geotiff import read_targets
from uspi_batch.mosaic.heading import CHAIN_AUTO_MIN_ANCHORS, check_heading
from uspi_batch.mosaic.options import MosaicOptions
from uspi_batch.mosaic.project import Projection, apply_h, project_frames, telemetry_poses
from uspi_batch.mosaic.qa import FrameTable
from uspi_batch.mosaic.refine import PairMatches, register_frames
from uspi_batch.mosaic.select import coverage_filter, select_frames
from uspi_batch.mosaic.sfm import POSES_SFM, recover_poses
from uspi_batch.mosaic.terrain import terrain_loader
from uspi_batch.mosaic.write import write_outputs

F64 = NDArray[np.float64]


def match_residuals_px(
    pairs: list[PairMatches], H_final: dict[int, F64], res_m: float
) -> tuple[dict[int, list[float]], float]:
    """Distances between matched features through the two frames' final mappings (output px).

    Returns the distances per row (each pair's distances count for both of its rows) and
    the median over every match (NaN without matches).
    """
    per_frame: dict[int, list[float]] = {i: [] for i in H_final}
    all_res: list[F64] = []
    for pm in pairs:
        if pm.i in H_final and pm.k in H_final:
            d = (
                np.linalg.norm(
                    apply_h(H_final[pm.i], pm.xy_i) - apply_h(H_final[pm.k], pm.xy_k), axis=1
                )
                / res_m
            )
            all_res.append(d)
            per_frame[pm.i].extend(d.tolist())
            per_frame[pm.k].extend(d.tolist())
    median = float(np.median(np.concatenate(all_res))) if all_res else float("nan")
    return per_frame, median


def mark_refined(table: FrameTable, adjustment: dict[int, str], sfm_rows: set[int]) -> None:
    """The QA table's ``refinement_status`` says how each accepted row ended: ``refined``
    where its final mapping comes from the images (adjusted, or posed by SfM), with
    ``refinement_model`` ``sfm`` or ``adjusted`` where the sequential pass had no model of its
    own, else the adjustment's outcome (``telemetry_unlinked``, ``rejected_*``); the
    sequential pass's own outcome stays in ``sequential_status``. So the rows ``refined``
    here are the summary's ``refined`` (`refined_count`)."""
    df = table.df
    rows = sorted(adjustment)
    df.loc[rows, "sequential_status"] = df.loc[rows, "refinement_status"]
    for i in rows:
        if adjustment[i] == ADJ_SEQUENTIAL:
            continue  # no adjustment ran: the sequential outcome is the final one
        if not (adjustment[i] == ADJ_ADJUSTED or i in sfm_rows):
            # On its telemetry after all (unlinked, or put back): the adjustment says why.
            df.at[i, "refinement_status"], df.at[i, "refinement_model"] = adjustment[i], ""
            continue
        if df.at[i, "refinement_status"] != "refined" or not df.at[i, "refinement_model"]:
            df.at[i, "refinement_model"] = "sfm" if i in sfm_rows else "adjusted"
        df.at[i, "refinement_status"] = "refined"


def refined_count(qa: Any) -> int:
    """Frames whose final mapping comes from the images: adjusted, posed by structure from
    motion, or refined by the sequential pass when no adjustment ran."""
    return int(
        (
            (qa["adjustment"] == ADJ_ADJUSTED)
            | (qa["poses"] == POSES_SFM)
            | ((qa["adjustment"] == ADJ_SEQUENTIAL) & (qa["sequential_status"] == "refined"))
        ).sum()
    )


def geotiff_tags(
    frames: int, accepted: int, refined: int, median_residual_px: float, adjust: dict[str, float]
) -> dict[str, str]:
    """The GeoTIFFs' GDAL metadata: ``TIFFTAG_SOFTWARE`` and the georegistration figures
    (``USPI_*``; a figure that was not computed, such as a median residual without matches
    or the adjustment's corrections without an adjustment, is left out rather than NaN).
    No checkpoint RMS: the mosaic has no ground truth to measure it against."""
    tags = {
        "TIFFTAG_SOFTWARE": f"uspi-batch {__version__}",
        "USPI_FRAMES": str(frames),
        "USPI_FRAMES_ACCEPTED": str(accepted),
        "USPI_FRAMES_REFINED": str(refined),
    }
    figures = {
        "USPI_MEDIAN_RESIDUAL_PX": median_residual_px,
        "USPI_ADJUST_RMS_POSITION_CORRECTION_M": adjust.get("rms_position_correction_m"),
        "USPI_ADJUST_RMS_ATTITUDE_CORRECTION_DEG": adjust.get("rms_attitude_correction_deg"),
    }
    tags.update({k: f"{v:.4g}" for k, v in figures.items() if v is not None and np.isfinite(v)})
    return tags


def mosaic_canvas(
    flight_crs: Any, H_final: dict[int, F64], projs: dict[int, Projection], opts: MosaicOptions
) -> tuple[Canvas, float]:
    """The canvas over the final footprints: resolution ``--resolution-m`` or the first
    accepted frame's GSD (4 significant digits), coarsened to ``--max-memory-mb``."""
    accepted = sorted(H_final)
    res_m = opts.resolution_m or float(f"{projs[accepted[0]].gsd_m:.4g}")
    fps_crs = [apply_h(H_final[i], projs[i].footprint_px) for i in accepted]
    canvas, coarsen = make_canvas(flight_crs, fps_crs, res_m, opts.max_memory_mb)
    if coarsen > 1.0:
        warn(
            f"mosaic canvas coarsened {coarsen:.2f}x to {canvas.res_m:.4f} m/px to fit --max-memory-mb {opts.max_memory_mb:g}"
        )
    return canvas, coarsen


def build_mosaic(ws: Any, out: str | Path, options: MosaicOptions | None = None) -> dict[str, Any]:
    """Build the mosaic of workspace `ws` into `out` (+ sidecars); return a summary.

    The summary: counts (``frames``, ``accepted``, ``refined``, ``skipped`` per reason), the
    CRS, resolution and size of the canvas, the median match residual (px), the adjustment's
    statistics, timings per stage, the web bounds, the warnings, and per accepted frame
    (keyed by the workspace's frame number) the final and telemetry mappings ``H_final``,
    ``H_telemetry`` (undistorted px -> output CRS metres) and ``corner_shifts_m`` (per
    footprint vertex, how far it moved from the telemetry).
    """
    opts = options or MosaicOptions()
    opts.validate()
    out = Path(out)
    t_start = time.perf_counter()
    timings: dict[str, float] = {}
    flight = open_flight(ws, opts)
    targets = read_targets(Path(opts.targets)) if opts.targets is not None else None  # fail fast
    dem = open_dem(opts.terrain, opts.dem_vertical) if opts.terrain is not None else None
    table = FrameTable(flight.frames)

    select_frames(flight, opts, table)
    poses = telemetry_poses(flight, opts)
    # Heading sanity: the images' camera yaw against the telemetry's (warned; applied under
    # --heading-from images, or auto on a strong discrepancy), before any footprint is drawn.
    t0 = time.perf_counter()
    heading, turn = check_heading(flight, opts, table, *poses)
    timings["heading_s"] = time.perf_counter() - t0
    applied_deg = turn.applied_deg(poses[0])
    if turn:
        poses = (turn.apply(poses[0]), poses[1])
    projected = project_frames(flight, opts, table, poses)
    coverage_filter(flight, projected, opts, table)
    projs = projected.projs
    timings["project_s"] = time.perf_counter() - t_start

    t0 = time.perf_counter()
    # Poses (and an uncalibrated camera) from the images, before the frames are cached.
    pose_stats = recover_poses(flight, projected, opts, table, turn)
    timings["poses_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    # One cache of decoded + undistorted frames serves registration and blending.
    loader = undistorted_loader(flight)
    if dem is not None:  # the frames corrected onto the DEM, so H_tel is right for them
        loader = terrain_loader(loader, flight, projected, dem)
    elif projected.surface is not None:  # ... or onto the surface of the SfM points
        loader = terrain_loader(loader, flight, projected, projected.surface)
    cache = FrameCache(
        loader,
        {i: p.footprint_px for i, p in projs.items()},
        int(opts.cache_mb * 2**20),
        weights=opts.blend == "feather",  # only the feather blend reads them
    )
    reg = register_frames(flight, projected, cache, opts, table)
    timings["register_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    H_final, adjust_stats, adjustment = adjust_frames(flight, projected, reg, opts)
    timings["adjust_s"] = time.perf_counter() - t0
    mark_refined(table, adjustment, projected.sfm_rows)
    accepted = sorted(projs)

    canvas, coarsen = mosaic_canvas(flight.crs, H_final, projs, opts)
    per_frame, median_residual_px = match_residuals_px(reg.pairs, H_final, canvas.res_m)
    table.set(
        accepted,
        # From the telemetry footprint, also where the prior was an SfM pose.
        corner_shift_m=[
            float(projected.corner_shifts_m(i, H_final[i], projs[i].footprint_px).mean())
            for i in accepted
        ],
        residual_px=[float(np.median(per_frame[i])) if per_frame[i] else np.nan for i in accepted],
        adjustment=[adjustment[i] for i in accepted],
        shift_bound_m=[projected.shift_bound_m(i, opts.max_corner_shift_m) for i in accepted],
        # The final footprint in the output CRS (metres), as WKT (shapely's, 3 decimals: mm).
        footprint_wkt=[
            shapely.to_wkt(
                Polygon(apply_h(H_final[i], projs[i].footprint_px)), rounding_precision=3
            )
            for i in accepted
        ],
    )

    t0 = time.perf_counter()
    plan = plan_blend(canvas, H_final, projs, cache, opts)
    if plan.gain:
        table.set(sorted(plan.gain), gain=[plan.gain[i] for i in sorted(plan.gain)])
    timings["seams_gains_s"] = time.perf_counter() - t0
    qa = table.final(accepted)
    frame_no = flight.frame_numbers
    # Provenance: the blend's row + 1 -> the workspace's frame number + 1 (0 stays none).
    lut = np.r_[0, np.asarray(frame_no, np.int64) + 1].astype(np.uint32)
    tiles = (
        (x0, y0, bgr, a, lut[p]) for x0, y0, bgr, a, p in blend_tiles(plan, cache, canvas, opts)
    )
    refined = refined_count(qa)
    tags = geotiff_tags(flight.n, len(accepted), refined, median_residual_px, adjust_stats)
    bounds = write_outputs(out, canvas, tiles, qa, targets, opts, timings, tags, flight.native16)
    timings["total_s"] = time.perf_counter() - t_start
    return {
        "out": str(out),
        "sensor": flight.sensor,
        "crs": canvas.crs.to_string(),
        "resolution_m": canvas.res_m,
        "coarsened": coarsen,
        "width_px": canvas.width,
        "height_px": canvas.height,
        "frames": flight.n,
        "accepted": len(accepted),
        "skipped": table.skip_counts(),
        # Frames whose final mapping comes from the matches (adjusted, or refined by the
        # sequential pass when no adjustment ran); the sequential pass's own count beside it.
        "refined": refined,
        "refined_sequential": int((qa["sequential_status"] == "refined").sum()),
        "median_residual_px": median_residual_px,
        "poses": pose_stats,
        "adjust": adjust_stats,
        "heading": {
            **heading.as_dict(),  # with auto_takes_images: what auto decides on this check
            **(
                {"auto_takes_images": turn.chain["anchors"] >= CHAIN_AUTO_MIN_ANCHORS}
                if turn.chain  # a GPS-only flight: auto chains the images' yaw on enough anchors
                else {}
            ),
            "heading_from": opts.heading_from,
            "applied_deg": applied_deg,
            **({"chain": turn.chain} if turn.chain else {}),
        },
        "blend": opts.blend,
        "compress": opts.compress,
        "native16": flight.native16,
        "timings": timings,
        "bounds": bounds,
        # Keyed by the workspace's frame number (undistorted px -> output CRS metres).
        "H_final": {int(frame_no[i]): H_final[i] for i in accepted},
        "H_telemetry": {int(frame_no[i]): projected.telemetry(i).H_crs_from_px for i in accepted},
        # How far each vertex of the final footprint moved from the telemetry footprint (m;
        # the QA table's corner_shift_m is their mean).
        "corner_shifts_m": {
            int(frame_no[i]): projected.corner_shifts_m(i, H_final[i], projs[i].footprint_px)
            for i in accepted
        },
        "canvas": canvas,
        "warnings": take_warnings(),
    }
