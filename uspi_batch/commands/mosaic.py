"""`uspi-batch mosaic FLIGHT --out X.tif`: the georeferenced mosaic (Section III-D)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from uspi_batch.commands import options as opt
from uspi_batch.commands._app import command
from uspi_batch.io.dem import parse_terrain
from uspi_batch.mosaic import MosaicOptions
from uspi_batch.mosaic.step import MosaicInputs, MosaicSummary, run

_D = MosaicOptions()
_POSITIVE = {"lo": 0.0, "lo_open": True}


@command("mosaic")
def mosaic(
    flight: opt.Flight,
    out: Annotated[
        Path,
        typer.Option(
            "--out",
            help="output GeoTIFF (COG); X.png, X.bounds.json, X.html, X.frames.csv beside it",
        ),
    ],
    force: opt.Force = False,
    sensor: opt.Sensor = _D.sensor,
    frames_from: Annotated[
        Path | None,
        typer.Option("--frames-from", help="annotation file: only frames flagged mosaic=true"),
    ] = _D.frames_from,
    fps: Annotated[
        float | None,
        opt.num("--fps", help="take frames at this rate (Hz) instead of all", hi=1e4, **_POSITIVE),
    ] = _D.fps,
    min_new_coverage: Annotated[
        float,
        opt.num(
            "--min-new-coverage",
            help="skip a frame adding less than this fraction of new ground",
            lo=0.0,
            hi=1.0,
        ),
    ] = _D.min_new_coverage,
    plane: Annotated[
        str,
        typer.Option(
            "--plane", help="ground plane: nominal (U=0) or range (through the range beam's hit)"
        ),
    ] = _D.plane,
    max_range_m: Annotated[
        float,
        opt.num(
            "--max-range-m",
            help="clip oblique footprints at this slant range (m)",
            hi=1e6,
            **_POSITIVE,
        ),
    ] = _D.max_range_m,
    min_depression_deg: opt.MinDepressionDeg = _D.min_depression_deg,
    crs: Annotated[
        str | None, typer.Option("--crs", help="output CRS (default: UTM zone of the origin)")
    ] = _D.crs,
    resolution_m: Annotated[
        float | None,
        opt.num(
            "--resolution-m",
            help="canvas resolution (m/px; default: first frame's GSD)",
            hi=1e5,
            **_POSITIVE,
        ),
    ] = _D.resolution_m,
    max_memory_mb: Annotated[
        float,
        opt.num(
            "--max-memory-mb",
            help="cap on the canvas raster (RGBA) size; coarsens the resolution",
            hi=1048576.0,
            **_POSITIVE,
        ),
    ] = _D.max_memory_mb,
    keyframes: Annotated[
        int, typer.Option("--keyframes", min=1, help="ring buffer of keyframes for refinement")
    ] = _D.keyframes,
    match_keyframes: Annotated[
        int,
        typer.Option(
            "--match-keyframes", min=1, help="best-overlapping keyframes matched per frame"
        ),
    ] = _D.match_keyframes,
    matcher: Annotated[
        str, typer.Option("--matcher", help="orb (BF Hamming + ratio test) or sift (FLANN)")
    ] = _D.matcher,
    max_corner_shift_m: Annotated[
        float,
        opt.num(
            "--max-corner-shift-m",
            help="sequential pass: reject a refinement moving the corners more than this; adjustment: corners move at most max(this, 3 sigma of the prior) (m)",
            hi=1e5,
            **_POSITIVE,
        ),
    ] = _D.max_corner_shift_m,
    no_refine: Annotated[
        bool, typer.Option("--no-refine", help="telemetry projection only")
    ] = not _D.refine,
    no_adjust: Annotated[
        bool, typer.Option("--no-adjust", help="skip the global least-squares adjustment")
    ] = not _D.adjust,
    blend: Annotated[
        str,
        typer.Option("--blend", help="full (graph-cut + gain + multi-band), feather, or average"),
    ] = _D.blend,
    assume_nadir: Annotated[
        bool,
        typer.Option(
            "--assume-nadir",
            help="camera straight down, heading from the GPS track (GPS-only inputs)",
        ),
    ] = _D.assume_nadir,
    hfov_deg: opt.HfovDeg = _D.hfov_deg,
    estimate_hfov: Annotated[
        bool,
        typer.Option(
            "--estimate-hfov",
            help="estimate the field of view from consecutive frames against the GPS track (nadir, replaces the workspace camera)",
        ),
    ] = _D.estimate_hfov,
    gps_sigma_m: Annotated[
        float,
        opt.num(
            "--gps-sigma-m",
            help="telemetry position uncertainty for the adjustment, per horizontal axis (m)",
            hi=1e4,
            **_POSITIVE,
        ),
    ] = _D.gps_sigma_m,
    gps_sigma_v_m: Annotated[
        float | None,
        opt.num(
            "--gps-sigma-v-m",
            help="vertical position uncertainty (m; default 1.5 x --gps-sigma-m)",
            hi=1e4,
            **_POSITIVE,
        ),
    ] = _D.gps_sigma_v_m,
    adjust_model: Annotated[
        str,
        typer.Option(
            "--adjust-model",
            help="global adjustment unknowns: pose (6 per frame) or homography (8 per frame)",
        ),
    ] = _D.adjust_model,
    attitude_sigma_deg: Annotated[
        float | None,
        opt.num(
            "--attitude-sigma-deg",
            help="telemetry attitude uncertainty for the adjustment (deg; default 1, 5 with --assume-nadir)",
            hi=180.0,
            **_POSITIVE,
        ),
    ] = _D.attitude_sigma_deg,
    targets: Annotated[
        Path | None,
        typer.Option(
            "--targets", help="target report (CSV/GeoJSON from `locate`) to mark on the HTML map"
        ),
    ] = _D.targets,
    compress: Annotated[
        str,
        typer.Option(
            "--compress",
            help="GeoTIFF codec: deflate (lossless, predictor 2) or jpeg (YCbCr + internal mask; visual mosaics, several times smaller)",
        ),
    ] = _D.compress,
    jpeg_quality: Annotated[
        int | None,
        typer.Option(
            "--jpeg-quality",
            min=1,
            max=100,
            help="JPEG quality of --compress jpeg, 1-100 (default 85); ignored with deflate",
        ),
    ] = _D.jpeg_quality,
    pixel_unit: Annotated[
        str | None,
        typer.Option(
            "--pixel-unit",
            help="what a 16-bit single-band sensor records (centikelvin, decikelvin, kelvin, counts): the GeoTIFF band's unit and scale",
        ),
    ] = _D.pixel_unit,
    tile_px: Annotated[
        int,
        typer.Option("--tile-px", min=64, max=65536, help="blending tile size (px): bounds memory"),
    ] = _D.tile_px,
    terrain: opt.Terrain = None,
    dem_vertical: opt.DemVertical = None,
    calibration: opt.CalibrationFile = None,
    heading_from: Annotated[
        str,
        typer.Option(
            "--heading-from",
            help="camera yaw: telemetry (warn when the images contradict it), images (the flight's offset measured from frame pairs; under --assume-nadir every frame's yaw from the chain of the images), or auto (images on a strong, consistent discrepancy, and always under --assume-nadir with 3 anchors)",
        ),
    ] = _D.heading_from,
    poses: Annotated[
        str,
        typer.Option(
            "--poses",
            help="camera poses: sfm (structure from motion on the frames, placed on the GPS track), telemetry, or auto (sfm where the attitude is not recorded)",
        ),
    ] = _D.poses,
) -> MosaicSummary:
    """Georeferenced mosaic: telemetry projection, keyframe refinement, seams + gain + multi-band, COG GeoTIFF."""
    options = MosaicOptions(
        sensor=sensor,
        frames_from=frames_from,
        fps=fps,
        min_new_coverage=min_new_coverage,
        plane=plane,
        max_range_m=max_range_m,
        min_depression_deg=min_depression_deg,
        crs=crs,
        resolution_m=resolution_m,
        max_memory_mb=max_memory_mb,
        keyframes=keyframes,
        match_keyframes=match_keyframes,
        matcher=matcher,
        max_corner_shift_m=max_corner_shift_m,
        refine=not no_refine,
        adjust=not no_adjust,
        blend=blend,
        assume_nadir=assume_nadir,
        hfov_deg=hfov_deg,
        estimate_hfov=estimate_hfov,
        gps_sigma_m=gps_sigma_m,
        attitude_sigma_deg=attitude_sigma_deg,
        gps_sigma_v_m=gps_sigma_v_m,
        adjust_model=adjust_model,
        targets=targets,
        tile_px=tile_px,
        terrain=None if terrain is None else parse_terrain(terrain),
        dem_vertical=dem_vertical,
        compress=compress,
        jpeg_quality=jpeg_quality,
        calibration=calibration,
        heading_from=heading_from,
        poses=poses,
        pixel_unit=pixel_unit,
    )
    return run(MosaicInputs(flight, out, force), options)
