"""Camera poses from the images: structure from motion with pycolmap, placed on the GPS track.

For flights whose telemetry has positions but no (or a poor) attitude, the frames the coverage
filter accepted are reconstructed by pycolmap (COLMAP 4): SIFT features on the undistorted
frames (downscaled to ``work_px`` on the long side), matched only between pairs that the GPS
track says can overlap (`gps_pairs`: never exhaustive), verified two-view geometries, the
incremental mapper with the pipeline's own K held fixed, then a similarity transform of each
reconstruction onto the GPS positions (`align_to_gps`: pycolmap's LO-RANSAC Sim3d for the
inliers, then a least-squares polish that also holds the mean viewing direction near the
telemetry's, so that a straight leg, whose camera centres alone leave the roll about the
track free, is still fixed).

The result, `SfmPoses`, is each registered row's camera position in the origin's ENU frame and
its rotation ``R_enu0_from_cam`` (OpenCV camera axes: x right, y down, z forward, the
pipeline's); `apply_sfm_poses` makes them the frames' poses (and the adjustment's priors).
Rows SfM could not place keep their telemetry with a reason; when SfM fails as a whole the
stage warns and every row keeps its telemetry (``sfm_failed: ...``). Everything is done in a
temporary folder that is always removed; nothing is downloaded.

Pixel conventions: the pipeline's pixels have (0, 0) at the centre of the top-left pixel
(OpenCV), COLMAP's at its top-left corner; `colmap_params` and `_to_pipeline_px` convert.
"""

from __future__ import annotations

import math
import os
import shutil
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from functools import partial
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from uspi_batch.log import warn
from uspi_batch.mosaic.frames import MosaicFlight, undistorted_loader
from uspi_batch.mosaic.heading import HeadingTurn
from uspi_batch.mosaic.options import MosaicOptions
from uspi_batch.mosaic.project import (
    ProjectedFrames,
    apply_h,
    heading_from_track,
    poses_for_frames,
    prior_corner_sigma_m,
    project_frame,
)
from uspi_batch.mosaic.qa import FrameTable

F64 = NDArray[np.float64]
Img = NDArray[Any]

#: Per-row outcomes written to the QA table's ``poses`` column.
POSES_SFM = "sfm"
POSES_TELEMETRY = "telemetry"
#: Reasons a row keeps its telemetry pose (QA ``sfm_status``).
SFM_REGISTERED = "registered"
SFM_NOT_REGISTERED = "sfm_not_registered"  # the mapper did not place the frame
SFM_REJECTED_AXIS = "sfm_rejected_axis"  # its optical axis far from the telemetry's
SFM_REJECTED_SHIFT = "sfm_rejected_shift"  # its footprint beyond the telemetry bound
SFM_GPS_OUTLIER = "sfm_gps_outlier"  # placed, but far from its GPS position after the Sim3
SFM_FAILED = "sfm_failed"  # SfM failed as a whole: ``sfm_failed: <why>``
SFM_UNREADABLE = "sfm_unreadable"  # the frame could not be decoded
#: Fewest registered frames a reconstruction needs for a similarity onto the GPS track.
MIN_ALIGN_FRAMES = 3


@dataclass
class SfmSettings:
    """What the reconstruction is allowed to do (library options; defaults measured on the
    ZR10 flight, docs/mosaic.md)."""

    work_px: int = 1024  # long side of the frames given to SIFT
    max_features: int = 3000
    max_neighbors: int = 6  # GPS-nearest partners matched per frame
    sigma_pos_m: tuple[float, float, float] = (1.0, 1.0, 1.5)  # GPS per axis (E, N, U)
    sigma_axis_deg: float = 5.0  # the telemetry's viewing direction, as a weak prior
    threads: int = 1
    seed: int = 0
    # Refine the focal length and one radial distortion term (SIMPLE_RADIAL) with the poses:
    # for cameras without a calibration (a field of view from EXIF, --hfov-deg or
    # --estimate-hfov); a calibrated camera is held fixed.
    refine_intrinsics: bool = False


@dataclass
class SfmPoses:
    """What structure from motion gives the mosaic.

    Attributes:
        C_enu_m: per registered row, the camera centre in the origin's ENU frame (m).
        R_enu_from_cam: per registered row, the camera rotation (OpenCV camera axes).
        status: per row given, ``registered`` or why it keeps its telemetry.
        ground_up_m: per registered row, the median height U (ENU m) of its
            reconstruction's 3D points: the ground plane that frame's mapping uses (nominal
            U = 0 is the origin's height, which a survey's ground need not be at; with a
            tilted camera a wrong plane height moves the footprint by the error times the
            tilt's tangent).
        failed: ``""``, or why SfM failed as a whole (then `C_enu_m` is empty).
        stats: figures for the summary (frames, pairs, models, reprojection error,
            GPS residual after the similarity, seconds).
    """

    C_enu_m: dict[int, F64] = field(default_factory=dict)
    R_enu_from_cam: dict[int, F64] = field(default_factory=dict)
    status: dict[int, str] = field(default_factory=dict)
    ground_up_m: dict[int, float] = field(default_factory=dict)
    focal_px: float = math.nan  # refined focal length (the pipeline's full-size pixels)
    k1: float = math.nan  # refined radial distortion (OpenCV's k1, normalised coordinates)
    points_enu_m: F64 = field(default_factory=lambda: np.zeros((0, 3)))  # placed 3D points
    failed: str = ""
    stats: dict[str, float] = field(default_factory=dict)


# ---------------------------------------------------------------------------- pairs


def gps_pairs(enu_m: F64, reach_m: F64, max_neighbors: int) -> list[tuple[int, int]]:
    """Pairs of frames (indices into `enu_m`) worth matching, chosen by GPS proximity.

    Two frames are candidates when their horizontal distance is below the sum of their
    ground reaches `reach_m` (e.g. half the footprint's diagonal: the footprints can
    overlap); each frame keeps its `max_neighbors` candidates nearest in 3D (in a descent
    the frames at similar heights, whose scales SIFT can bridge, not the whole column),
    and consecutive frames (in the given order) are always paired when they are
    candidates, so a descent and a straight leg both stay chained. Sorted, i < k.
    """
    n = len(enu_m)
    diff = enu_m[:, None, :] - enu_m[None, :, :]
    d = np.hypot(diff[..., 0], diff[..., 1])
    d3 = np.linalg.norm(diff, axis=2)
    cand = d < (reach_m[:, None] + reach_m[None, :])
    np.fill_diagonal(cand, False)
    out: set[tuple[int, int]] = set()
    for i in range(n):
        js = np.flatnonzero(cand[i])
        js = js[np.argsort(d3[i, js], kind="stable")][:max_neighbors]
        out.update((min(i, j), max(i, j)) for j in js.tolist())
        if i + 1 < n and cand[i, i + 1]:
            out.add((i, i + 1))
    return sorted(out)


# ----------------------------------------------------------------------- alignment


def _sim_apply(x: F64, p: F64) -> F64:
    """Similarity p = (rotvec 3, log scale, t 3, ...) applied to points x (N, 3)."""
    return math.exp(p[3]) * Rotation.from_rotvec(p[:3]).apply(x) + p[4:7]


#: Clock offsets between the frames and the GPS track tried by the alignment (s): EXIF times
#: are often seconds off the GPS clock (the ZR10 camera: about 2 s), which moves every
#: frame along its track, the opposite way on opposite legs, beyond any similarity.
MAX_CLOCK_OFFSET_S = 5.0
#: The clock offset's weak prior (s): a single straight leg at constant speed cannot tell an
#: offset from a shift along the leg; the prior then keeps it near 0.
CLOCK_OFFSET_SIGMA_S = 2.0


def _ransac_sim(centres: F64, gps: F64, thr: float) -> tuple[F64, int, float] | None:
    """pycolmap's LO-RANSAC similarity centres -> gps: (params, inliers, inlier residual sum)."""
    import pycolmap  # heavy (COLMAP's C++ core): only when poses come from the images

    # pycolmap 4.2 returns a dict (its stubs still say Sim3d | None).
    found: Any = pycolmap.estimate_sim3d_robust(
        centres, gps, pycolmap.RANSACOptions(max_error=thr, random_seed=0)
    )
    if not found:
        return None
    sim = found["tgt_from_src"]
    R0 = Rotation.from_matrix(np.asarray(sim.rotation.matrix(), np.float64))
    p = np.r_[R0.as_rotvec(), math.log(float(sim.scale)), np.asarray(sim.translation, np.float64)]
    d = np.linalg.norm(_sim_apply(centres, p) - gps, axis=1)
    inl = d < thr
    return p, int(inl.sum()), float(d[inl].sum())


def _collinear_start(centres: F64, gps: F64, axes: F64, axes_prior: F64) -> F64 | None:
    """A similarity for centres on a line: the line onto the GPS line (direction and spread)
    and the mean viewing direction onto the prior's (Kabsch on those two directions)."""

    def line(x: F64) -> tuple[F64, F64]:
        d = np.linalg.svd(x - x.mean(axis=0))[2][0]
        return d, (x - x.mean(axis=0)) @ d

    d_rec, s_rec = line(centres)
    d_gps, s_gps = line(gps)
    if np.dot(s_rec, s_gps) < 0:  # the same order along both lines
        d_rec, s_rec = -d_rec, -s_rec
    if not s_rec.std() > 0:
        return None
    a_rec = axes.mean(axis=0)
    a_pri = axes_prior.mean(axis=0)
    R, _ = Rotation.align_vectors(
        np.stack([d_gps, a_pri / np.linalg.norm(a_pri)]),
        np.stack([d_rec, a_rec / np.linalg.norm(a_rec)]),
        weights=[10.0, 1.0],
    )
    scale = float(s_gps.std() / s_rec.std())
    t = gps.mean(axis=0) - scale * R.apply(centres.mean(axis=0))
    return np.r_[R.as_rotvec(), math.log(scale), t, 0.0]


def align_to_gps(
    centres: F64,
    gps_at: Callable[[float], F64],
    axes: F64,
    axes_prior: F64,
    sigma_pos_m: tuple[float, float, float],
    sigma_axis_rad: float,
) -> tuple[F64, NDArray[np.bool_]] | str:
    """Similarity and clock offset from a reconstruction's frame onto the GPS ENU frame.

    Returns ``(p, inliers)`` with ``p = (rotvec 3, log scale, t 3, clock offset s)``, or why
    not. `centres` (N, 3) are the reconstruction's camera centres; ``gps_at(dt)`` their GPS
    positions (ENU m) at the frames' times + dt seconds; `axes` and `axes_prior` the cameras'
    viewing directions in the reconstruction and the telemetry's guess of them in ENU
    (nadir: straight down). pycolmap's LO-RANSAC (`estimate_sim3d_robust`, threshold 3 sigma
    of the GPS) finds the inliers, for clock offsets on a 0.5 s grid within
    +-`MAX_CLOCK_OFFSET_S` (the most inliers win); then least squares on the inliers'
    positions (per-axis GPS sigmas), the clock offset (prior `CLOCK_OFFSET_SIGMA_S`) and the
    mean viewing direction (one weak residual at `sigma_axis_rad`, times sqrt(N), so that it
    decides only what the positions leave free) polishes it, started from RANSAC's rotation
    and from it turned 90, 180 and 270 deg about the track's main direction (a straight leg
    leaves that roll to the direction prior alone).
    """
    n = len(centres)
    if n < MIN_ALIGN_FRAMES:
        return f"only {n} frames registered"
    sig = np.asarray(sigma_pos_m, np.float64)
    thr = 3.0 * float(np.linalg.norm(sig))
    best_grid: tuple[int, float, float, F64] | None = None
    for dt in np.arange(-MAX_CLOCK_OFFSET_S, MAX_CLOCK_OFFSET_S + 1e-9, 0.5):
        got = _ransac_sim(centres, gps_at(float(dt)), thr)
        if got is not None:
            key = (got[1], -got[2], -abs(float(dt)))
            if best_grid is None or key > best_grid[:3]:
                best_grid = (*key, np.r_[got[0], dt])
    if best_grid is None:  # RANSAC needs non-collinear centres: a straight leg
        p0 = _collinear_start(centres, gps_at(0.0), axes, axes_prior)
        if p0 is None:
            return "no similarity between the reconstruction and the GPS track"
    else:
        p0 = best_grid[3]
    inl = np.linalg.norm(_sim_apply(centres, p0) - gps_at(float(p0[7])), axis=1) < thr
    if inl.sum() < MIN_ALIGN_FRAMES:
        return f"only {int(inl.sum())} frames agree with the GPS track within {thr:.1f} m"
    c = centres[inl]
    mean_prior = axes_prior[inl].mean(axis=0)
    mean_prior /= np.linalg.norm(mean_prior)
    w_axis = math.sqrt(len(c)) / sigma_axis_rad

    def fun(p: F64) -> F64:
        r_pos = ((_sim_apply(c, p) - gps_at(float(p[7]))[inl]) / sig).ravel()
        a = Rotation.from_rotvec(p[:3]).apply(axes[inl]).mean(axis=0)
        r_axis = (a / np.linalg.norm(a) - mean_prior) * w_axis
        return np.r_[r_pos, r_axis, p[7] / CLOCK_OFFSET_SIGMA_S]

    g = gps_at(float(p0[7]))[inl]
    _, _, vt = np.linalg.svd(g - g.mean(axis=0))
    lo = np.r_[np.full(7, -np.inf), -MAX_CLOCK_OFFSET_S]
    hi = np.r_[np.full(7, np.inf), MAX_CLOCK_OFFSET_S]
    best = None
    for turn in (0.0, 90.0, 180.0, 270.0):
        Rt = Rotation.from_rotvec(math.radians(turn) * vt[0]) * Rotation.from_rotvec(p0[:3])
        start = np.r_[Rt.as_rotvec(), p0[3], np.zeros(3), p0[7]]
        # the turn keeps the centroid where RANSAC put it
        start[4:7] = g.mean(axis=0) - math.exp(p0[3]) * Rt.apply(c.mean(axis=0))
        r = least_squares(fun, start, bounds=(lo, hi), method="trf", x_scale=1.0)
        if best is None or r.cost < best.cost:
            best = r
    assert best is not None
    p = np.asarray(best.x, np.float64)
    inl = np.linalg.norm(_sim_apply(centres, p) - gps_at(float(p[7])), axis=1) < thr
    return p, inl


# ------------------------------------------------------------------- reconstruction


def colmap_camera(K: F64, scale: tuple[float, float], radial: bool) -> tuple[str, str]:
    """COLMAP camera model and parameters of the pipeline's K for frames resized by `scale`
    (sx, sy), in COLMAP's pixel convention (the top-left pixel's corner at 0, 0): PINHOLE
    ``fx,fy,cx,cy``, or with `radial` SIMPLE_RADIAL ``f,cx,cy,k`` (k = 0 to start)."""
    sx, sy = scale
    cx, cy = (K[0, 2] + 0.5) * sx, (K[1, 2] + 0.5) * sy
    if radial:
        vals: tuple[float, ...] = (0.5 * (K[0, 0] * sx + K[1, 1] * sy), cx, cy, 0.0)
        return "SIMPLE_RADIAL", ",".join(repr(float(v)) for v in vals)
    vals = (K[0, 0] * sx, K[1, 1] * sy, cx, cy)
    return "PINHOLE", ",".join(repr(float(v)) for v in vals)


def thread_budget() -> int:
    """Threads SfM may use: the CPUs this process may run on, capped by ``OMP_NUM_THREADS``
    or ``OPENBLAS_NUM_THREADS`` when set (a dask worker's nanny sets them to 1)."""
    try:
        n = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        n = os.cpu_count() or 1
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        v = os.environ.get(var, "")
        if v.isdigit() and int(v) > 0:
            n = min(n, int(v))
    return max(1, n)


@contextmanager
def _quiet_colmap() -> Iterator[None]:
    """COLMAP logs every image and every bundle adjustment through glog: errors only."""
    import pycolmap  # heavy: see align_to_gps

    before = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 2
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = before


def _mapper_options(s: SfmSettings, n: int) -> Any:
    import pycolmap  # heavy: see align_to_gps

    mo = pycolmap.IncrementalPipelineOptions()
    mo.num_threads = s.threads
    mo.random_seed = s.seed
    mo.min_model_size = MIN_ALIGN_FRAMES
    mo.min_num_matches = 15
    # Intrinsics refined only when asked (an uncalibrated camera): the mosaic then uses them.
    mo.ba_refine_focal_length = s.refine_intrinsics
    mo.ba_refine_principal_point = False
    mo.ba_refine_extra_params = s.refine_intrinsics
    mo.mapper.abs_pose_refine_focal_length = s.refine_intrinsics
    mo.mapper.abs_pose_refine_extra_params = s.refine_intrinsics
    mo.mapper.num_threads = s.threads
    mo.mapper.random_seed = s.seed
    # Survey frames see nearly flat ground from 20-120 m with baselines of a few to tens of
    # metres: the default 16 deg initial triangulation angle would refuse every pair.
    mo.mapper.init_min_tri_angle = 4.0
    mo.mapper.init_min_num_inliers = 50
    mo.triangulation.random_seed = s.seed
    mo.max_num_models = max(1, n // MIN_ALIGN_FRAMES)
    return mo


def reconstruct(
    folder: Path,
    names: list[str],
    camera: tuple[str, str],
    pairs: list[tuple[str, str]],
    s: SfmSettings,
    timings: dict[str, float],
) -> list[Any]:
    """pycolmap: features, the given pairs matched and verified, incremental mapping.

    Returns the reconstructions (largest first; an empty list when nothing was mapped) and
    puts the seconds of each part in `timings`.
    """
    import pycolmap  # heavy: see align_to_gps

    pycolmap.set_random_seed(s.seed)
    t0 = time.perf_counter()
    db = folder / "sfm.db"
    reader = pycolmap.ImageReaderOptions(camera_model=camera[0], camera_params=camera[1])
    ext = pycolmap.FeatureExtractionOptions(num_threads=s.threads, use_gpu=False)
    ext.sift.max_num_features = s.max_features
    pycolmap.extract_features(
        db,
        folder / "images",
        image_names=names,
        camera_mode=pycolmap.CameraMode.SINGLE,
        reader_options=reader,
        extraction_options=ext,
        device=pycolmap.Device.cpu,
    )
    timings["extract_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    pair_file = folder / "pairs.txt"
    pair_file.write_text("".join(f"{a} {b}\n" for a, b in pairs), encoding="utf-8")
    match = pycolmap.FeatureMatchingOptions(num_threads=s.threads, use_gpu=False)
    verify = pycolmap.TwoViewGeometryOptions()
    verify.ransac.random_seed = s.seed
    pycolmap.match_image_pairs(
        db,
        matching_options=match,
        pairing_options=pycolmap.ImportedPairingOptions(match_list_path=pair_file),
        verification_options=verify,
        device=pycolmap.Device.cpu,
    )
    timings["match_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    out = folder / "sparse"
    out.mkdir()
    recs = pycolmap.incremental_mapping(
        db, folder / "images", out, options=_mapper_options(s, len(names))
    )
    timings["map_s"] = time.perf_counter() - t0
    return sorted(recs.values(), key=lambda r: -r.num_reg_images())


def _rec_poses(rec: Any) -> dict[str, tuple[F64, F64]]:
    """Image name -> (camera centre, R_world_from_cam) in the reconstruction's frame."""
    out = {}
    for im in rec.images.values():
        if not im.has_pose:
            continue
        cfw = im.cam_from_world()
        R_cw = np.asarray(cfw.rotation.matrix(), np.float64)
        out[im.name] = (np.asarray(im.projection_center(), np.float64), R_cw.T)
    return out


def sfm_poses(
    rows: list[int],
    load: Callable[[int], Img],
    K: F64,
    size_px: tuple[int, int],
    track: Callable[[list[int], float], F64],
    reach_m: dict[int, float],
    axis_prior: dict[int, F64],
    settings: SfmSettings | None = None,
) -> SfmPoses:
    """Structure from motion of `rows` (undistorted frames from `load`, the pinhole `K` of
    size `size_px` = (width, height)), placed on their GPS positions.

    ``track(rows, dt)`` gives the GPS positions (ENU m, (N, 3)) of `rows` at their capture
    times + dt seconds (the alignment also finds the camera's clock offset); `reach_m` is
    each row's ground reach (half its footprint's diagonal) for the GPS pairs,
    `axis_prior` the telemetry's viewing direction (ENU unit vector). Never raises on bad
    imagery: a failure is ``SfmPoses.failed`` with the reason.
    """
    s = settings or SfmSettings()
    result = SfmPoses(status=dict.fromkeys(rows, SFM_NOT_REGISTERED))
    if len(rows) < MIN_ALIGN_FRAMES:
        result.failed = f"{len(rows)} frames (at least {MIN_ALIGN_FRAMES} needed)"
        return result
    w, h = size_px
    scale = min(1.0, s.work_px / max(w, h))
    ws, hs = max(1, round(w * scale)), max(1, round(h * scale))
    sxy = (ws / w, hs / h)
    name = {r: f"f{r:06d}.png" for r in rows}
    folder = Path(tempfile.mkdtemp(prefix="uspi-sfm-"))
    try:
        (folder / "images").mkdir()
        readable = []
        for r in rows:
            try:
                img = load(r)
            except Exception:  # a frame that cannot be decoded stays out
                result.status[r] = SFM_UNREADABLE
                continue
            small = cv2.resize(img, (ws, hs), interpolation=cv2.INTER_AREA) if scale < 1 else img
            cv2.imwrite(str(folder / "images" / name[r]), small, [cv2.IMWRITE_PNG_COMPRESSION, 1])
            readable.append(r)
        rows = readable
        enu = track(rows, 0.0)
        reach = np.array([reach_m[r] for r in rows])
        idx_pairs = gps_pairs(enu, reach, s.max_neighbors)
        if not idx_pairs:
            result.failed = "no two frames close enough on the GPS track to overlap"
            return result
        pairs = [(name[rows[a]], name[rows[b]]) for a, b in idx_pairs]
        with _quiet_colmap():
            recs = reconstruct(
                folder,
                [name[r] for r in rows],
                colmap_camera(K, sxy, s.refine_intrinsics),
                pairs,
                s,
                result.stats,
            )
        result.stats["pairs"] = float(len(pairs))
        result.stats["models"] = float(len(recs))
        _place(recs, name, track, axis_prior, s, result)
        if s.refine_intrinsics and recs and result.C_enu_m:
            params = np.asarray(next(iter(recs[0].cameras.values())).params, np.float64)
            result.focal_px = float(params[0]) / sxy[0]
            result.k1 = float(params[3])
    except Exception as err:  # COLMAP's C++ errors surface as RuntimeError: a reason, not a crash
        result.failed = f"{type(err).__name__}: {err}"[:200]
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    if not result.C_enu_m and not result.failed:
        result.failed = "no reconstruction could be placed on the GPS track"
    if result.failed:
        result.C_enu_m.clear()
        result.R_enu_from_cam.clear()
    return result


def _place(
    recs: list[Any],
    name: dict[int, str],
    track: Callable[[list[int], float], F64],
    axis_prior: dict[int, F64],
    s: SfmSettings,
    result: SfmPoses,
) -> None:
    """Align each reconstruction (largest first) onto the GPS track; a row placed by a larger
    one is not taken again. Fills `result` in place."""
    row_of = {v: k for k, v in name.items()}
    why = []
    reproj = []
    gps_res = []
    offsets: list[tuple[int, float]] = []
    for rec in recs:
        poses = {
            row_of[nm]: p for nm, p in _rec_poses(rec).items() if row_of[nm] not in result.C_enu_m
        }
        rr = sorted(poses)
        if len(rr) < MIN_ALIGN_FRAMES:
            continue
        C = np.array([poses[r][0] for r in rr])
        Rw = np.array([poses[r][1] for r in rr])
        axes = Rw[:, :, 2]  # the optical axis (camera z) in the reconstruction's frame
        fit = align_to_gps(
            C,
            partial(track, rr),
            axes,
            np.array([axis_prior[r] for r in rr]),
            s.sigma_pos_m,
            math.radians(s.sigma_axis_deg),
        )
        if isinstance(fit, str):
            why.append(fit)
            continue
        p, inl = fit
        # One ground plane per reconstruction (the median height of its points): frames on
        # planes of their own would disagree where they overlap by the planes' difference
        # times the tangent of the viewing angle.
        xyz = np.array([pt.xyz for pt in rec.points3D.values()], np.float64).reshape(-1, 3)
        xyz_enu = _sim_apply(xyz, p) if len(xyz) else np.zeros((0, 3))
        ground = float(np.median(xyz_enu[:, 2])) if len(xyz) else math.nan
        result.points_enu_m = np.vstack([result.points_enu_m, xyz_enu])
        Rs = Rotation.from_rotvec(p[:3]).as_matrix()
        C_enu = _sim_apply(C, p)
        gps = track(rr, float(p[7]))
        offsets.append((len(rr), float(p[7])))
        for n, r in enumerate(rr):
            if not inl[n]:
                result.status[r] = SFM_GPS_OUTLIER
                continue
            result.C_enu_m[r] = C_enu[n]
            result.R_enu_from_cam[r] = Rs @ Rw[n]
            result.ground_up_m[r] = ground
            result.status[r] = SFM_REGISTERED
            gps_res.append(float(np.linalg.norm(C_enu[n] - gps[n])))
        reproj.append(float(rec.compute_mean_reprojection_error()))
    result.stats["registered"] = float(len(result.C_enu_m))
    if reproj:
        result.stats["mean_reprojection_error_px"] = float(np.mean(reproj))
        result.stats["median_gps_residual_m"] = float(np.median(gps_res))
        result.stats["clock_offset_s"] = max(offsets)[1]  # the largest model's
    if not result.C_enu_m and why:
        result.failed = why[0]


# ----------------------------------------------------------------------- the surface


@dataclass
class SfmSurface:
    """The reconstruction's points as a height field: the DEM the frames are corrected onto.

    A grid of `cell_m` cells over the points (ENU east/north from `e0`, `n0`), each the median
    height U of its points, empty cells filled from the nearest full one and the grid
    median-filtered (3x3); beyond the grid the nearest edge cell. Over canopy it is the
    canopy's surface (the frames then agree where they see the trees), over open ground the
    ground. `heights` answers like `uspi_batch.io.dem.RasterDem.heights` (ellipsoidal m),
    so `mosaic.terrain` uses it unchanged, and never NaN: frames beyond the points keep the
    nearest height instead of being masked.
    """

    local: Any
    e0: float
    n0: float
    cell_m: float
    up_m: F64  # (ny, nx)

    @classmethod
    def from_points(cls, local: Any, pts_enu: F64, cell_m: float) -> SfmSurface | None:
        if len(pts_enu) < 10:
            return None
        from scipy import ndimage  # only with a surface to build

        e0, n0 = pts_enu[:, 0].min(), pts_enu[:, 1].min()
        ij = np.floor((pts_enu[:, :2] - [e0, n0]) / cell_m).astype(np.int64)
        nx, ny = int(ij[:, 0].max()) + 1, int(ij[:, 1].max()) + 1
        if nx * ny > 4_000_000:  # a bounded grid: coarser cells for a wide block
            return cls.from_points(local, pts_enu, cell_m * math.sqrt(nx * ny / 4_000_000))
        flat = ij[:, 1] * nx + ij[:, 0]
        order = np.argsort(flat, kind="stable")
        cells, start = np.unique(flat[order], return_index=True)
        cell_up = np.full(ny * nx, np.nan)
        for c, part in zip(cells, np.split(pts_enu[order, 2], start[1:]), strict=True):
            cell_up[c] = np.median(part)
        grid: Any = cell_up.reshape(ny, nx)
        empty = ~np.isfinite(grid)
        if empty.any():
            idx = ndimage.distance_transform_edt(empty, return_distances=False, return_indices=True)
            grid = grid[tuple(idx)]
        grid = ndimage.median_filter(grid, size=3, mode="nearest")
        return cls(local, float(e0), float(n0), float(cell_m), np.asarray(grid, np.float64))

    def heights(self, lat_deg: F64, lon_deg: F64) -> F64:
        """Ellipsoidal heights (m) at the points, bilinear between cell centres."""
        lat, lon = np.asarray(lat_deg, np.float64), np.asarray(lon_deg, np.float64)
        enu = self.local.enu_from_geodetic(lat.ravel(), lon.ravel(), np.zeros(lat.size))
        ny, nx = self.up_m.shape
        x = np.clip((enu[:, 0] - self.e0) / self.cell_m - 0.5, 0.0, nx - 1.0)
        y = np.clip((enu[:, 1] - self.n0) / self.cell_m - 0.5, 0.0, ny - 1.0)
        x0 = np.minimum(np.floor(x).astype(np.int64), max(nx - 2, 0))
        y0 = np.minimum(np.floor(y).astype(np.int64), max(ny - 2, 0))
        x1, y1 = np.minimum(x0 + 1, nx - 1), np.minimum(y0 + 1, ny - 1)
        fx, fy = x - x0, y - y0
        g = self.up_m
        u = (
            g[y0, x0] * (1 - fx) * (1 - fy)
            + g[y0, x1] * fx * (1 - fy)
            + g[y1, x0] * (1 - fx) * fy
            + g[y1, x1] * fx * fy
        )
        _, _, h = self.local.geodetic_from_enu(np.c_[enu[:, :2], u])
        return np.asarray(h, np.float64).reshape(lat.shape)


# ------------------------------------------------------------------------ the stage

#: The adjustment's attitude prior for frames posed by SfM (deg): their relative attitudes are
#: far better than this, the block's absolute tilt is as good as the GPS baselines make it.
SFM_ATTITUDE_SIGMA_DEG = 1.0


#: Cells of the SfM surface per footprint reach (half a footprint's diagonal).
SURFACE_CELLS_PER_REACH = 20.0


def pose_source(opts: MosaicOptions, flight: MosaicFlight) -> tuple[str, str]:
    """``(sfm | telemetry, why)``: where the frames' poses will come from under ``--poses``."""
    if opts.poses != "auto":
        return opts.poses, f"--poses {opts.poses}"
    q = flight.frames["qw"] if "qw" in flight.frames.columns else None
    recorded = q is not None and bool(np.isfinite(q.to_numpy(np.float64)).any())
    if opts.assume_nadir:
        return POSES_SFM, "no recorded attitude (--assume-nadir): orientation from the images"
    if not recorded:
        return POSES_SFM, "the telemetry has no attitude: orientation from the images"
    return POSES_TELEMETRY, "recorded attitude"


def _track(flight: MosaicFlight) -> Callable[[list[int], float], F64]:
    """``track(rows, dt)``: the rows' GPS positions (ENU m) at their times + dt s, from the
    workspace's telemetry of the frames' vehicle (the frames' own positions where the
    telemetry has none)."""
    fr = flight.frames
    tel = flight.ws.telemetry
    if "system_id" in tel.columns and "system_id" in fr.columns and len(fr):
        tel = tel[tel["system_id"] == fr["system_id"].iloc[0]]
    tel = tel.dropna(subset=["lat_deg", "lon_deg"]).sort_values("t_ns")
    alt = flight.ws.ellipsoidal_alt_m(tel) if len(tel) else np.zeros(0)
    # the telemetry's clock (a --calibration's time offset applied)
    t_fr = np.asarray(flight.calibration.times_ns(fr["t_ns"].to_numpy(np.int64)), np.int64)
    own = flight.local.enu_from_geodetic(
        fr["lat_deg"].to_numpy(np.float64), fr["lon_deg"].to_numpy(np.float64), flight.alt_m
    )
    ok = np.isfinite(alt)
    if ok.sum() < 2:
        return lambda rows, dt: own[rows]
    tt = tel["t_ns"].to_numpy(np.int64)[ok]
    enu = flight.local.enu_from_geodetic(
        tel["lat_deg"].to_numpy(np.float64)[ok], tel["lon_deg"].to_numpy(np.float64)[ok], alt[ok]
    )

    def track(rows: list[int], dt: float) -> F64:
        q = (t_fr[rows] + round(dt * 1e9)).astype(np.float64)
        return np.stack([np.interp(q, tt.astype(np.float64), enu[:, j]) for j in range(3)], 1)

    return track


def recover_poses(
    flight: MosaicFlight,
    projected: ProjectedFrames,
    opts: MosaicOptions,
    table: FrameTable,
    turn: HeadingTurn | None = None,
) -> dict[str, Any]:
    """Stage *poses*: structure from motion for the accepted frames where ``--poses`` asks.

    Registered frames get their SfM pose in ``projected`` (pose, projection on the
    reconstruction's ground plane, a prior with `SFM_ATTITUDE_SIGMA_DEG`; the telemetry
    projection kept in ``telemetry_projs``) unless their optical axis is implausible
    (`_apply`); the QA table's ``poses`` / ``sfm_status`` say which and why. With an
    uncalibrated camera (no distortion coefficients) the focal length and one radial term
    are refined with the poses and become the mosaic's camera (``flight.cam``; every
    projection is redone with it). Runs before the frame cache exists (the camera may
    change). `turn`: the heading stage's turn of the telemetry poses (kept when a
    clock offset redoes them). Returns figures for the summary; a failure of the whole is a
    warning and a reason, never an exception.
    """
    source, why = pose_source(opts, flight)
    projs = projected.projs
    rows = sorted(projs)
    table.set(rows, poses=POSES_TELEMETRY)
    if source != POSES_SFM or not opts.refine or len(rows) < MIN_ALIGN_FRAMES:
        # (fewer frames than a similarity needs: nothing to reconstruct, nothing to warn of)
        return {"source": POSES_TELEMETRY, "why": why}
    t0 = time.perf_counter()
    decode = undistorted_loader(flight)
    cam = flight.cam
    settings = SfmSettings(
        sigma_pos_m=(opts.gps_sigma_m, opts.gps_sigma_m, opts.gps_sigma_v()),
        threads=thread_budget(),
        refine_intrinsics=not cam.has_distortion,
    )
    reach = {}
    for r in rows:
        g = apply_h(projs[r].H_enu_from_px, projs[r].footprint_px)
        reach[r] = float(np.max(np.linalg.norm(g - projected.pose.enu0_m[r, :2], axis=1)))
    axis = {r: np.asarray(projected.pose.R_enu0_from_cam[r], np.float64)[:, 2] for r in rows}
    res = sfm_poses(
        rows,
        lambda r: decode(r)[0],
        cam.K,
        (cam.width_px, cam.height_px),
        _track(flight),
        reach,
        axis,
        settings,
    )
    seconds = time.perf_counter() - t0
    if res.failed:
        warn(f"poses from the images failed ({res.failed}): the frames keep their telemetry")
        table.set(rows, sfm_status=f"{SFM_FAILED}: {res.failed}")
        return {"source": POSES_TELEMETRY, "why": f"{SFM_FAILED}: {res.failed}", "sfm_s": seconds}
    offset = res.stats.get("clock_offset_s", 0.0)
    shifted = abs(offset) >= MIN_CLOCK_OFFSET_S
    if shifted:
        _shift_clock(flight, projected, offset, opts, turn)
    camera = _adopt_camera(flight, res)
    if camera or shifted:
        _reproject(flight, projected, opts)
    # The telemetry footprints (at the corrected clock, with the refined camera): the
    # reference every final footprint is measured from and held to.
    projected.telemetry_projs = dict(projected.projs)
    projected.telemetry_sigma_m = dict(projected.prior_sigma_m)
    placed, rejected = _apply(flight, projected, res, opts)
    if placed and opts.terrain is None:
        cell = float(np.median([reach[r] for r in placed])) / SURFACE_CELLS_PER_REACH
        projected.surface = SfmSurface.from_points(flight.local, res.points_enu_m, cell)
    if placed:
        sp = sorted(placed)
        table.set(sp, plane=[projected.projs[r].plane for r in sp])
        table.set(sp, gsd_m=[projected.projs[r].gsd_m for r in sp])
    for r in rows:
        st = res.status.get(r, SFM_NOT_REGISTERED)
        if st == SFM_REGISTERED and r not in placed:
            st = rejected.get(r, SFM_REJECTED_AXIS)
        table.set([r], sfm_status=st, poses=POSES_SFM if r in placed else POSES_TELEMETRY)
    if shifted:
        warn(
            f"the frames' times are {offset:+.2f} s off the GPS track (found by aligning the "
            "structure from motion to it): every frame's telemetry is taken at the corrected time"
        )
    return {
        "source": POSES_SFM,
        "why": why,
        "sfm_s": seconds,
        "sfm_frames": float(len(placed)),
        **camera,
        **res.stats,
    }


#: A refined camera is taken only within these bounds (focal over the initial one, |k1|).
FOCAL_RATIO_RANGE = (0.6, 1.6)
MAX_K1 = 0.5


#: A clock offset found by the alignment smaller than this (s) is left alone.
MIN_CLOCK_OFFSET_S = 0.25


def _shift_clock(
    flight: MosaicFlight,
    projected: ProjectedFrames,
    offset_s: float,
    opts: MosaicOptions,
    turn: HeadingTurn | None,
) -> None:
    """Telemetry poses of every row at its capture time + `offset_s` (positions from the
    track; under ``--assume-nadir`` the heading from the track too; a recorded attitude is
    the frame's own)."""
    fr = flight.frames.copy()
    enu = _track(flight)(list(range(flight.n)), offset_s)
    lat, lon, h = flight.local.geodetic_from_enu(enu)
    fr["lat_deg"], fr["lon_deg"] = lat, lon
    heading = None
    if opts.assume_nadir:
        t_tel = np.asarray(flight.calibration.times_ns(fr["t_ns"].to_numpy(np.int64)), np.int64)
        t = t_tel + round(offset_s * 1e9)
        heading = heading_from_track(flight.ws.telemetry, t, flight.local)
    pose, _ = poses_for_frames(
        fr,
        flight.local,
        flight.cam,
        flight.ws.gimbal_frame,
        assume_nadir=opts.assume_nadir,
        heading_rad=heading,
        gimbal_fixed_rpy_deg=flight.ws.gimbal_fixed_rpy_deg,
        alt_m=np.asarray(h, np.float64),
    )
    if turn:
        pose = turn.apply(pose)
    rows = sorted(projected.projs)
    ok = np.isfinite(pose.enu0_m[rows]).all(axis=1)
    for r in np.asarray(rows)[~ok].tolist():  # keep what the shifted track cannot give
        for name in ("enu0_m", "R_enu0_from_cam", "ecef_m", "R_ecef_from_cam"):
            getattr(pose, name)[r] = getattr(projected.pose, name)[r]
    projected.pose = pose


def _reproject(flight: MosaicFlight, projected: ProjectedFrames, opts: MosaicOptions) -> None:
    """Every projected row's telemetry projection and prior again (a new camera or clock)."""
    rng_m = flight.frames["range_m"].to_numpy(np.float64) if "range_m" in flight.frames else None
    for r in list(projected.projs):
        p = project_frame(
            flight.cam,
            projected.pose,
            r,
            flight.local,
            flight.to_crs,
            plane=opts.plane,
            range_m=float(rng_m[r]) if rng_m is not None else math.nan,
            max_range_m=opts.max_range_m,
            min_depression_deg=opts.min_depression_deg,
        )
        if isinstance(p, str):  # kept as it was: the coverage filter accepted it so
            continue
        projected.projs[r] = p
        projected.prior_sigma_m[r] = prior_corner_sigma_m(
            flight.cam,
            np.asarray(projected.pose.enu0_m[r], np.float64),
            np.asarray(projected.pose.R_enu0_from_cam[r], np.float64),
            p.up_m,
            p.footprint_px,
            (opts.gps_sigma_m, opts.gps_sigma_m, opts.gps_sigma_v()),
            math.radians(opts.attitude_sigma()),
        )


def _adopt_camera(flight: MosaicFlight, res: SfmPoses) -> dict[str, float]:
    """Make the SfM-refined focal length and k1 the mosaic's camera when they were refined
    and are plausible; figures for the summary (empty when the camera is kept)."""
    cam = flight.cam
    f0 = 0.5 * (cam.K[0, 0] + cam.K[1, 1])
    ratio = res.focal_px / f0
    if not (math.isfinite(ratio) and FOCAL_RATIO_RANGE[0] < ratio < FOCAL_RATIO_RANGE[1]):
        return {}
    if not abs(res.k1) < MAX_K1:
        return {}
    K = np.array(cam.K, np.float64, copy=True)
    K[0, 0] = K[1, 1] = res.focal_px
    flight.cam = replace(cam, K=K, dist=np.array([res.k1, 0.0, 0.0, 0.0, 0.0]))

    def hfov(f: float) -> float:
        return math.degrees(2 * math.atan(cam.width_px / (2 * f)))

    warn(
        f"camera refined by structure from motion: horizontal field of view {hfov(res.focal_px):.2f} deg "
        f"(was {hfov(f0):.2f}), radial distortion k1 {res.k1:+.4f}"
    )
    return {"hfov_deg": hfov(res.focal_px), "hfov_before_deg": hfov(f0), "k1": res.k1}


#: A registered frame whose optical axis is further than this from the telemetry's (deg) is
#: taken for a wrong registration and keeps its telemetry (``sfm_rejected_axis``).
SFM_MAX_AXIS_DEG = 30.0


def _apply(
    flight: MosaicFlight, projected: ProjectedFrames, res: SfmPoses, opts: MosaicOptions
) -> tuple[set[int], dict[int, str]]:
    """Make the SfM poses the frames' poses; return the rows that took them and why the
    others did not (`SFM_REJECTED_AXIS`, `SFM_REJECTED_SHIFT`).

    A row's SfM pose must have a footprint on its ground plane (the median height of the
    points it sees) and an optical axis within `SFM_MAX_AXIS_DEG` of the telemetry's; the
    footprint must keep every corner within the row's telemetry bound
    (`ProjectedFrames.shift_bound_m`: 3 sigma of the telemetry prior, at least
    ``--max-corner-shift-m``).
    """
    pose = projected.pose
    for name in ("enu0_m", "R_enu0_from_cam", "ecef_m", "R_ecef_from_cam"):
        setattr(pose, name, np.array(getattr(pose, name), np.float64, copy=True))
    local = flight.local
    rng_m = flight.frames["range_m"].to_numpy(np.float64) if "range_m" in flight.frames else None
    sig_pos = (opts.gps_sigma_m, opts.gps_sigma_m, opts.gps_sigma_v())
    placed: set[int] = set()
    rejected: dict[int, str] = {}
    for r, C in res.C_enu_m.items():
        old = (pose.enu0_m[r].copy(), pose.R_enu0_from_cam[r].copy())
        pose.enu0_m[r], pose.R_enu0_from_cam[r] = C, res.R_enu_from_cam[r]
        p = project_frame(
            flight.cam,
            pose,
            r,
            local,
            flight.to_crs,
            plane=opts.plane,
            range_m=float(rng_m[r]) if rng_m is not None else math.nan,
            max_range_m=opts.max_range_m,
            min_depression_deg=opts.min_depression_deg,
            sfm_up_m=res.ground_up_m.get(r),
        )
        axis_deg = math.degrees(
            math.acos(float(np.clip(old[1][:, 2] @ res.R_enu_from_cam[r][:, 2], -1.0, 1.0)))
        )
        if isinstance(p, str) or axis_deg > SFM_MAX_AXIS_DEG:
            pose.enu0_m[r], pose.R_enu0_from_cam[r] = old
            rejected[r] = SFM_REJECTED_AXIS
            continue
        # Held to the telemetry's reach like every frame: an SfM pose that puts the frame
        # beyond its telemetry bound (a weakly tied frame, a model drifting away from the
        # GPS) is not taken.
        shift = projected.corner_shifts_m(r, p.H_crs_from_px, p.footprint_px)
        if not float(shift.max()) <= projected.shift_bound_m(r, opts.max_corner_shift_m):
            pose.enu0_m[r], pose.R_enu0_from_cam[r] = old
            rejected[r] = SFM_REJECTED_SHIFT
            continue
        pose.ecef_m[r] = local.ecef_from_enu(C[None])[0]
        pose.R_ecef_from_cam[r] = local.R_ecef_from_enu0 @ res.R_enu_from_cam[r]
        projected.projs[r] = p
        projected.prior_sigma_m[r] = prior_corner_sigma_m(
            flight.cam,
            C,
            res.R_enu_from_cam[r],
            p.up_m,
            p.footprint_px,
            sig_pos,
            math.radians(SFM_ATTITUDE_SIGMA_DEG),
        )
        placed.add(r)
    projected.sfm_rows = placed
    projected.sfm_attitude_sigma_deg = SFM_ATTITUDE_SIGMA_DEG
    return placed, rejected
