"""Telemetry projection of frames onto the ground plane (paper Section III-D, eq. 12).

Axes and conventions:

- Image pixels are *undistorted* pixels: the frame is first remapped (`cv2.remap`) to the
  pinhole camera with the same K, so a ground plane maps to it by a homography. ``u`` right,
  ``v`` down, (0, 0) the centre of the top-left pixel (OpenCV).
- Ground points are first found in the origin's ENU frame (metres) by the locate step's ray
  construction (`uspi_batch.geometry.geolocate`): the pixel ray ``R_enu0_from_cam K^-1 p``
  intersected with the plane ``U = U_p`` (nominal ``U_p = 0``; range-referenced: the height
  of the range beam's hit). That intersection is itself a homography, written in closed form
  by `homography_enu_from_px`.
- The footprint is the undistorted image rectangle clipped to the half-plane of rays that
  point down (``d_U < 0``), projected to the ground and clipped to the disk that is both
  within ``max_range_m`` slant range and at a depression of at least ``min_depression_deg``:
  an oblique frame whose top sees the horizon keeps its near part instead of being dropped
  or stretched to infinity.
- The output CRS (UTM by default) is not ENU: they differ by grid convergence and scale. Each
  frame's pixel -> CRS homography ``H_crs_from_px`` is the DLT (eq. 12) fit on a grid of
  footprint points carried ENU -> geodetic -> CRS (pyproj); over a footprint the map
  ENU -> UTM is affine to well below a millimetre.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
import pandas as pd
import shapely
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation
from shapely.geometry import Polygon

from uspi_batch.geometry.camera import Camera
from uspi_batch.geometry.geodesy import LocalFrame
from uspi_batch.geometry.geolocate import CameraPose, beam_hit
from uspi_batch.geometry.rotations import quat_from_zyx_deg
from uspi_batch.mosaic.frames import MosaicFlight
from uspi_batch.mosaic.options import MosaicOptions
from uspi_batch.mosaic.qa import (
    SK_ABOVE_HORIZON,
    SK_NO_INTERSECTION,
    SK_TOO_LARGE,
    FrameTable,
)
from uspi_batch.workspace import poses_of_frames

F64 = NDArray[np.float64]
Img = NDArray[Any]  # images: uint8/float32, as OpenCV hands them back

# Rays closer to the horizon than this (d_U > -_MIN_DOWN * |d|) are never intersected: the
# disk clip below removes their far hits anyway, and this keeps every vertex finite.
_MIN_DOWN = 1e-3


@dataclass
class Projection:
    """One frame's telemetry projection.

    Attributes:
        H_enu_from_px: undistorted pixel -> ENU (E, N) on the plane, closed form.
        H_crs_from_px: undistorted pixel -> output CRS (x, y) metres, DLT of eq. 12.
        footprint_px: (M, 2) clipped footprint polygon in undistorted pixels.
        footprint_crs: (M, 2) the same polygon in the output CRS.
        gsd_m: ground sample distance at the footprint's centroid (m per pixel).
        clipped: the footprint was clipped (horizon, range or depression limit).
        plane: ``nominal`` or ``range`` (the plane actually used).
        up_m: height U of that plane in the local ENU frame (m).
    """

    H_enu_from_px: F64
    H_crs_from_px: F64
    footprint_px: F64
    footprint_crs: F64
    gsd_m: float
    clipped: bool
    plane: str
    up_m: float = 0.0
    extra: dict[str, Any] = field(default_factory=dict)


def apply_h(H: F64, pts: F64) -> F64:
    """Apply a 3x3 homography to (N, 2) points."""
    p = np.asarray(pts, dtype=np.float64)
    q = p @ H[:, :2].T + H[:, 2]
    return q[:, :2] / q[:, 2:3]


def homography_enu_from_px(cam: Camera, pose_enu0_m: F64, R_enu0_from_cam: F64, up_m: float) -> F64:
    """Closed-form homography from undistorted pixels to (E, N) on the plane U = up_m.

    With ``d = M p`` (``M = R K^-1``) and ``t = (U_p - C_U) / d_U``, the ground point is
    ``C + t d``; multiplied through by ``d_U`` it is linear in ``p``.
    """
    M = R_enu0_from_cam @ np.linalg.inv(cam.K)
    C = pose_enu0_m
    h = up_m - C[2]
    H = np.stack([C[0] * M[2] + h * M[0], C[1] * M[2] + h * M[1], M[2]])
    return H / np.linalg.norm(H)


def disk_polygon(center: F64, radius_m: float, n: int = 96) -> Polygon:
    a = np.linspace(0.0, 2 * math.pi, n, endpoint=False)
    return Polygon(np.c_[center[0] + radius_m * np.cos(a), center[1] + radius_m * np.sin(a)])


def clip_halfplane(poly: F64, a: F64, b: float) -> F64:
    """Clip a convex polygon (M, 2) to ``a . p <= b`` (Sutherland-Hodgman, one edge)."""
    out: list[F64] = []
    n = len(poly)
    for i in range(n):
        p, q = poly[i], poly[(i + 1) % n]
        fp, fq = float(a @ p - b), float(a @ q - b)
        if fp <= 0:
            out.append(p)
        if (fp < 0 < fq) or (fq < 0 < fp):
            out.append(p + (q - p) * (fp / (fp - fq)))
    return np.array(out, dtype=np.float64).reshape(-1, 2)


def poses_for_frames(
    frames: pd.DataFrame,
    local: LocalFrame,
    cam: Camera,
    gimbal_frame: str,
    *,
    assume_nadir: bool = False,
    heading_rad: F64 | None = None,
    gimbal_fixed_rpy_deg: tuple[float, float, float] | None = None,
    alt_m: F64 | None = None,
) -> tuple[CameraPose, NDArray[np.object_]]:
    """Camera poses for every row, and a skip reason (or ``""``) per row.

    `alt_m`: ellipsoidal altitudes of the rows (default: the ``alt_m`` column). The poses are
    the workspace's (`uspi_batch.workspace.poses_of_frames`); with `assume_nadir` the body is
    level with the given heading and the camera looks straight down (gimbal pitch -90
    relative to the body), whatever attitude columns say.
    """
    n = len(frames)
    attitude = None
    if assume_nadir:
        hd = np.zeros(n) if heading_rad is None else np.nan_to_num(heading_rad)
        q_body = quat_from_zyx_deg(np.zeros(n), np.zeros(n), np.degrees(hd))
        q_gim = quat_from_zyx_deg(np.zeros(n), np.full(n, -90.0), np.zeros(n))
        attitude, gimbal_frame = (q_body, q_gim), "body"
    alt = frames["alt_m"].to_numpy(np.float64) if alt_m is None else np.asarray(alt_m, np.float64)
    fp = poses_of_frames(
        frames, local, cam, gimbal_frame, alt, gimbal_fixed_rpy_deg, attitude=attitude
    )
    return fp.pose, np.where(fp.ok, "", fp.status).astype(object)


def heading_from_track(
    telemetry: pd.DataFrame,
    t_ns: NDArray[np.int64],
    local: LocalFrame,
    half_window_s: float = 1.5,
    min_speed_mps: float = 0.5,
) -> F64:
    """Vehicle heading (rad, clockwise from north) from the GPS track around each time.

    Central difference of the interpolated track over +-`half_window_s`; where the
    vehicle is slower than `min_speed_mps` the last valid heading is held (first: next).
    """
    tel = telemetry.dropna(subset=["lat_deg", "lon_deg"]).sort_values("t_ns")
    if len(tel) < 2:
        return np.zeros(len(t_ns))
    tt = tel["t_ns"].to_numpy(np.int64)
    enu = local.enu_from_geodetic(
        tel["lat_deg"].to_numpy(), tel["lon_deg"].to_numpy(), np.zeros(len(tel)) + local.alt0_m
    )
    dt = int(half_window_s * 1e9)
    q = np.asarray(t_ns, dtype=np.int64)
    e1, e0 = np.interp(q + dt, tt, enu[:, 0]), np.interp(q - dt, tt, enu[:, 0])
    n1, n0 = np.interp(q + dt, tt, enu[:, 1]), np.interp(q - dt, tt, enu[:, 1])
    de, dn = e1 - e0, n1 - n0
    speed = np.hypot(de, dn) / (2 * half_window_s)
    hd = np.arctan2(de, dn)
    ok = speed >= min_speed_mps
    if not ok.any():
        return np.zeros(len(q))
    idx = np.where(ok, np.arange(len(q)), -1)
    idx = np.maximum.accumulate(idx)
    first = int(np.argmax(ok))
    idx[idx < 0] = first
    return hd[idx]


def project_frame(
    cam: Camera,
    pose: CameraPose,
    i: int,
    local: LocalFrame,
    to_crs: Any,
    *,
    plane: str = "nominal",
    range_m: float = math.nan,
    max_range_m: float = 500.0,
    min_depression_deg: float = 5.0,
    sfm_up_m: float | None = None,
) -> Projection | str:
    """Footprint and homographies of frame `i` of `pose`; a skip reason when none exists.

    `sfm_up_m`: the ground height the frame's structure from motion found (plane ``sfm``),
    used instead of the nominal plane (not instead of a valid range with ``--plane range``).
    """
    C = pose.enu0_m[i]
    R = pose.R_enu0_from_cam[i]
    up = 0.0
    used = "nominal"
    if sfm_up_m is not None and math.isfinite(sfm_up_m):
        up, used = float(sfm_up_m), "sfm"
    if plane == "range" and math.isfinite(range_m) and range_m > 0:
        _, hit = beam_hit(local, _slice_pose(pose, i), np.array([range_m]))
        up = float(hit[0, 2])
        used = "range"
    h = C[2] - up
    if not h > 0:
        return SK_NO_INTERSECTION
    w, hgt = cam.width_px, cam.height_px
    rect = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, hgt - 0.5], [-0.5, hgt - 0.5]])
    # d_U = a . [u, v, 1] with a = (R K^-1)[2]; keep d_U <= -_MIN_DOWN * |d| (approximately,
    # with |d| bounded by the rectangle's largest ray).
    Minv = R @ np.linalg.inv(cam.K)
    a3 = Minv[2]
    d_norm_max = float(np.max(np.linalg.norm(np.c_[rect, np.ones(4)] @ Minv.T, axis=1)))
    poly = clip_halfplane(rect, a3[:2], -a3[2] - _MIN_DOWN * d_norm_max)
    if len(poly) < 3 or abs(shapely.area(Polygon(poly))) < 1.0:
        return SK_ABOVE_HORIZON
    H_enu = homography_enu_from_px(cam, C, R, up)
    g = apply_h(H_enu, poly)
    # Horizontal radius of the usable ground disk around the nadir point.
    r_range = math.sqrt(max(max_range_m**2 - h * h, 0.0))
    r_dep = h / math.tan(math.radians(min_depression_deg)) if min_depression_deg > 0 else math.inf
    r_max = min(r_range, r_dep)
    if r_max <= 0:
        return SK_ABOVE_HORIZON
    ground = Polygon(g)
    if not ground.is_valid:
        ground = ground.buffer(0)
    disk = disk_polygon(C[:2], r_max)
    clipped = len(poly) != 4 or not ground.within(disk)
    clipped_poly = ground.intersection(disk) if clipped else ground
    if clipped_poly.is_empty or clipped_poly.area < 1e-6 or clipped_poly.geom_type != "Polygon":
        return SK_ABOVE_HORIZON
    g_fp = np.asarray(clipped_poly.exterior.coords, dtype=np.float64)[:-1]
    if not clipped:
        g_fp = g  # keep the exact rectangle corners (a polygon op may rotate their order)
        fp_px = rect
    else:
        fp_px = apply_h(np.asarray(np.linalg.inv(H_enu), dtype=np.float64), g_fp)
    # DLT (eq. 12) of pixel -> output CRS on a grid of footprint points.
    x0, y0 = fp_px.min(axis=0)
    x1, y1 = fp_px.max(axis=0)
    gu, gv = np.meshgrid(np.linspace(x0, x1, 5), np.linspace(y0, y1, 5))
    grid = np.c_[gu.ravel(), gv.ravel()]
    inside = shapely.contains_xy(Polygon(fp_px).buffer(1e-6), grid[:, 0], grid[:, 1])
    pts_px = np.vstack([fp_px, grid[inside]])
    pts_enu = apply_h(H_enu, pts_px)
    lat, lon, _ = local.geodetic_from_enu(np.c_[pts_enu, np.full(len(pts_enu), up)])
    xs, ys = to_crs(lon, lat)
    pts_crs = np.c_[xs, ys]
    H_crs = dlt_homography(pts_px, pts_crs)
    cen = np.asarray(Polygon(fp_px).centroid.coords[0])
    gsd = math.sqrt(abs(np.linalg.det(jacobian_h(H_crs, cen))))
    return Projection(H_enu, H_crs, fp_px, apply_h(H_crs, fp_px), gsd, bool(clipped), used, up)


def _slice_pose(pose: CameraPose, i: int) -> CameraPose:
    return CameraPose(**{k: v[i : i + 1] for k, v in vars(pose).items()})


def dlt_homography(src: F64, dst: F64) -> F64:
    """Normalised DLT (Hartley) on >= 4 correspondences (eq. 12); H[2, 2] = 1 if possible."""
    H, _ = cv2.findHomography(src.astype(np.float64), dst.astype(np.float64) - dst.mean(axis=0), 0)
    if H is None:
        raise ValueError("degenerate point set for the DLT")
    T = np.array([[1.0, 0.0, dst[:, 0].mean()], [0.0, 1.0, dst[:, 1].mean()], [0.0, 0.0, 1.0]])
    # The fit is done on centred targets: UTM coordinates of ~1e6 m would cost the DLT
    # digits; the translation is put back exactly afterwards.
    Hf: F64 = T @ H
    return Hf / Hf[2, 2]


def jacobian_h(H: F64, p: F64) -> F64:
    """2x2 Jacobian of the homography at point p (units of dst per unit of src)."""
    x = np.array([p[0], p[1], 1.0])
    q = H @ x
    J = (H[:2, :2] * q[2] - np.outer(q[:2], H[2, :2])) / (q[2] ** 2)
    return J


def prior_corner_sigma_m(
    cam: Camera,
    C_enu_m: F64,
    R_enu_from_cam: F64,
    up_m: float,
    footprint_px: F64,
    sigma_pos_m: tuple[float, float, float],
    sigma_att_rad: float,
) -> float:
    """One sigma (m) of the footprint corners on the ground under the frame's pose prior.

    First order: each corner's ground point is differentiated (central differences) with
    respect to the 3 position and 3 attitude (rotation vector) unknowns of the adjustment,
    and ``J diag(sigma^2) J^T`` gives the corner's covariance; the largest corner's RMS
    radius is returned. Far corners of an oblique frame get the large figure they should:
    a tilt moves distant ground more than near ground (at nadir, ``s^2 / h`` per radian).
    """
    sig = np.r_[np.asarray(sigma_pos_m, np.float64), np.full(3, sigma_att_rad)]
    steps = np.r_[np.full(3, 1e-3), np.full(3, 1e-5)]
    J = np.empty((len(footprint_px), 2, 6))
    for j in range(6):
        d = np.zeros(6)
        d[j] = steps[j]
        pts = []
        for sgn in (1.0, -1.0):
            R = Rotation.from_rotvec(sgn * d[3:]).as_matrix() @ R_enu_from_cam
            H = homography_enu_from_px(cam, C_enu_m + sgn * d[:3], R, up_m)
            pts.append(apply_h(H, footprint_px))
        J[:, :, j] = (pts[0] - pts[1]) / (2 * steps[j])
    var = np.einsum("cij,j,cij->c", J, sig**2, J)  # trace of each corner's 2x2 covariance
    return float(np.sqrt(var.max()))


def polygon_area(xy: F64) -> float:
    """Shoelace area of a polygon (M, 2), centred first (CRS coordinates are ~1e6 m)."""
    c = xy - xy.mean(axis=0)
    x, y = c[:, 0], c[:, 1]
    return abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))) / 2.0


@dataclass
class ProjectedFrames:
    """What the project stage hands on.

    Attributes:
        pose: the telemetry camera pose of every row (placeholders where a row was skipped).
        projs: the ground projection of every row that has one (row -> `Projection`).
        oblique: per row, the optical axis is less than ``oblique_depression_deg`` below
            the horizon (those frames get their own coverage threshold and keyframe count).
        prior_sigma_m: per projected row, one sigma (m) of its footprint corners under the
            telemetry's error model (`prior_corner_sigma_m`).
        sfm_rows: rows whose pose (in `pose` and `projs`) comes from structure from motion
            (`mosaic.sfm`); their attitude prior in the adjustment is
            `sfm_attitude_sigma_deg`.
        telemetry_projs: the telemetry projection of every row once SfM ran (at the
            corrected clock, with the refined camera): the reference of the QA table's corner
            shift and of the summary's ``H_telemetry`` (`projs` itself where absent).
        telemetry_sigma_m: per row, one sigma (m) of the telemetry footprint's corners (what
            `shift_bound_m` holds a final footprint to); `prior_sigma_m` where absent.
    """

    pose: CameraPose
    projs: dict[int, Projection]
    oblique: NDArray[np.bool_]
    prior_sigma_m: dict[int, float] = field(default_factory=dict)
    sfm_rows: set[int] = field(default_factory=set)
    sfm_attitude_sigma_deg: float = 1.0
    telemetry_projs: dict[int, Projection] = field(default_factory=dict)
    telemetry_sigma_m: dict[int, float] = field(default_factory=dict)
    # The SfM points as a height field (`sfm.SfmSurface`): the frames are corrected onto it
    # like onto a --terrain DEM (None: no SfM, or a DEM given).
    surface: Any = None

    def telemetry(self, i: int) -> Projection:
        """Row i's projection by its telemetry pose (even where SfM replaced it)."""
        return self.telemetry_projs.get(i, self.projs[i])

    def shift_bound_m(self, i: int, max_corner_shift_m: float) -> float:
        """How far row i's corners may move from its telemetry footprint:
        ``max(3 sigma of the telemetry prior, --max-corner-shift-m)``."""
        sigma = self.telemetry_sigma_m.get(i, self.prior_sigma_m.get(i, 0.0))
        return max(3.0 * sigma, max_corner_shift_m)

    def prior_bound_m(self, i: int, max_corner_shift_m: float) -> float:
        """How far row i's corners may move from its prior: ``max(3 sigma of the prior,
        --max-corner-shift-m)`` (the telemetry's, or an SfM pose's own, tighter)."""
        return max(3.0 * self.prior_sigma_m.get(i, 0.0), max_corner_shift_m)

    def corner_shifts_m(self, i: int, H_crs_from_px: F64, px: F64) -> F64:
        """Per vertex `px` of row i, how far `H_crs_from_px` moved it from the telemetry (m)."""
        H_tel = self.telemetry(i).H_crs_from_px
        return np.linalg.norm(apply_h(H_crs_from_px, px) - apply_h(H_tel, px), axis=1)


def telemetry_poses(
    flight: MosaicFlight, opts: MosaicOptions
) -> tuple[CameraPose, NDArray[np.object_]]:
    """Every row's telemetry camera pose and skip reason (``""`` when it has one): the recorded
    attitude, or under ``--assume-nadir`` a level body with the GPS track's heading."""
    fr = flight.frames
    heading = None
    if opts.assume_nadir:
        t_tel = flight.calibration.times_ns(fr["t_ns"].to_numpy(np.int64))
        heading = heading_from_track(flight.ws.telemetry, t_tel, flight.local)
    return poses_for_frames(
        fr,
        flight.local,
        flight.cam,
        flight.ws.gimbal_frame,
        assume_nadir=opts.assume_nadir,
        heading_rad=heading,
        gimbal_fixed_rpy_deg=flight.ws.gimbal_fixed_rpy_deg,
        alt_m=flight.alt_m,
    )


def project_frames(
    flight: MosaicFlight,
    opts: MosaicOptions,
    table: FrameTable,
    poses: tuple[CameraPose, NDArray[np.object_]] | None = None,
) -> ProjectedFrames:
    """Stage *project*: telemetry poses and ground footprints of the usable rows.

    Takes the flight, the options and the QA ledger (rows already skipped are left out);
    returns the poses, one `Projection` per row that has a footprint on the plane and the
    oblique flags. Rows without telemetry, attitude or footprint, and footprints over 25x
    the median area (a frame looking at the horizon must not blow up the canvas), get their
    skip reason in `table`. `poses`: the rows' poses and skip reasons (`telemetry_poses`,
    perhaps turned by the heading check); computed here when not given.
    """
    fr = flight.frames
    pose, why = poses if poses is not None else telemetry_poses(flight, opts)
    table.skip(slice(None), why)
    projs: dict[int, Projection] = {}
    n = flight.n
    rng_m = fr["range_m"].to_numpy(np.float64) if "range_m" in fr.columns else np.full(n, np.nan)
    for i in table.usable().tolist():
        p = project_frame(
            flight.cam,
            pose,
            i,
            flight.local,
            flight.to_crs,
            plane=opts.plane,
            range_m=float(rng_m[i]),
            max_range_m=opts.max_range_m,
            min_depression_deg=opts.min_depression_deg,
        )
        if isinstance(p, str):
            table.skip([i], p)
        else:
            projs[i] = p
    rows = sorted(projs)
    if rows:
        table.set(
            rows,
            clipped=[projs[i].clipped for i in rows],
            plane=[projs[i].plane for i in rows],
            gsd_m=[projs[i].gsd_m for i in rows],
        )
        areas = np.array([polygon_area(projs[i].footprint_crs) for i in rows])
        too_large = [i for i, a in zip(rows, areas, strict=True) if a > 25.0 * np.median(areas)]
        table.skip(too_large, SK_TOO_LARGE)
        for i in too_large:
            del projs[i]
    axis_up = np.asarray(pose.R_enu0_from_cam, np.float64)[:, 2, 2]
    with np.errstate(invalid="ignore"):
        oblique = np.degrees(np.arcsin(np.clip(-axis_up, -1.0, 1.0))) < opts.oblique_depression_deg
    sig_pos = (opts.gps_sigma_m, opts.gps_sigma_m, opts.gps_sigma_v())
    sig_att = math.radians(opts.attitude_sigma())
    prior = {
        i: prior_corner_sigma_m(
            flight.cam,
            np.asarray(pose.enu0_m[i], np.float64),
            np.asarray(pose.R_enu0_from_cam[i], np.float64),
            p.up_m,
            p.footprint_px,
            sig_pos,
            sig_att,
        )
        for i, p in projs.items()
    }
    return ProjectedFrames(pose, projs, oblique, prior)
