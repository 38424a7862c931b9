"""The flight as the mosaic sees it: one sensor's frames, their camera, decoding and caching.

`open_flight` picks the sensor, sorts its frames by time, chooses the camera (the workspace's,
or a distortion-free one from ``--hfov-deg`` / ``--estimate-hfov``) and the output CRS.
`FrameCache` decodes and undistorts frames on demand (LRU, bounded in bytes) for both
registration and blending, so each frame is decoded about once.
"""

from __future__ import annotations

import math
import threading
from collections import OrderedDict
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
import pandas as pd
from numpy.typing import NDArray
from pyproj import CRS

from uspi_batch.errors import MosaicError, UsageError
from uspi_batch.geometry.camera import Camera
from uspi_batch.geometry.geodesy import LocalFrame
from uspi_batch.geometry.rotations import quat_from_zyx_deg
from uspi_batch.io.calibration import SensorCalibration, as_calibration, calibrated_frames
from uspi_batch.log import warn
from uspi_batch.mosaic.canvas import lonlat_to, output_crs
from uspi_batch.mosaic.options import MosaicOptions
from uspi_batch.mosaic.radiometric import is_native16

F64 = NDArray[np.float64]
Img = NDArray[Any]  # images: uint8/float32, as OpenCV hands them back


def load_image(ws: Any, ref: str) -> Img:
    """A frame as 8-bit BGR (`FlightWorkspace.load_frame`); `ValueError` when unreadable."""
    try:
        img = ws.load_frame(ref)
    except OSError as err:
        raise ValueError(f"{ref}: {err.strerror or err}") from err
    if img.dtype != np.uint8:
        # 16-bit (e.g. radiometric thermal): stretch this frame's range; gains even it out.
        img = cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    return np.ascontiguousarray(img)


def load_native16(ws: Any, ref: str) -> Img:
    """A frame of a 16-bit single-band sensor as recorded (uint16, HxW); `ValueError` when
    unreadable or not 16-bit single-band like the sensor's other frames."""
    try:
        img = ws.load_frame(ref)
    except OSError as err:
        raise ValueError(f"{ref}: {err.strerror or err}") from err
    if not is_native16(img):
        bands = img.shape[2] if img.ndim == 3 else 1
        raise ValueError(
            f"{ref}: a {img.dtype} image of {bands} band(s) among 16-bit single-band frames"
        )
    return np.ascontiguousarray(img)


def sensor_is_native16(ws: Any, frames: pd.DataFrame) -> bool:
    """Whether the sensor's first decodable frame is 16-bit single-band (radiometric thermal):
    then the mosaic keeps its values (`uspi_batch.mosaic.radiometric`)."""
    for ref in frames["file"].astype(str):
        try:
            return is_native16(ws.load_frame(ref))
        except (OSError, ValueError):
            continue
    return False


@dataclass
class MosaicFlight:
    """One sensor's frames of a workspace, with what every stage needs to place them.

    Attributes:
        ws: the `FlightWorkspace`.
        sensor: the sensor mosaicked.
        frames: its frames (rows of ``frames.parquet``), sorted by time, index 0..n-1; every
            stage's per-frame arrays and dictionaries use this row index.
        cam: the camera model (undistorted pixels are those of its pinhole with the same K).
        local: the origin's ENU frame.
        crs: the output CRS; `to_crs` maps (lon_deg, lat_deg) to it.
        alt_m: ellipsoidal altitude of every frame (m; NaN where the telemetry has none).
        calibration: the sensor's `--calibration` (already applied to `frames` and `cam`;
            `times_ns` puts the frames' instants on the telemetry clock).
        native16: the frames are 16-bit single-band and are mosaicked at that depth.
    """

    ws: Any
    sensor: str
    frames: pd.DataFrame
    cam: Camera
    local: LocalFrame
    crs: CRS
    to_crs: Any
    alt_m: F64
    calibration: SensorCalibration = field(default_factory=SensorCalibration)
    native16: bool = False

    @property
    def n(self) -> int:
        return len(self.frames)

    @property
    def refs(self) -> NDArray[np.object_]:
        return self.frames["file"].astype(str).to_numpy()

    @property
    def frame_numbers(self) -> NDArray[np.int64]:
        return self.frames["frame"].to_numpy(np.int64)


def pick_sensor(ws: Any, frames: pd.DataFrame, sensor: str | None) -> str:
    """The sensor to mosaic: `sensor` if the workspace has frames of it, else the only one."""
    sensors = sorted(set(frames["sensor"].astype(str)))
    if sensor is not None:
        if sensor not in sensors:
            raise UsageError(f"--sensor {sensor!r}: the workspace has frames of {sensors}")
        return sensor
    if len(sensors) != 1:
        raise UsageError(
            f"{ws.path}: frames of several sensors {sensors}: choose one with --sensor"
        )
    return sensors[0]


def _first_frame_size(ws: Any, frames: pd.DataFrame, sensor: str) -> tuple[int, int]:
    for ref in frames["file"].astype(str):
        try:
            img = load_image(ws, ref)
        except ValueError:
            continue
        return img.shape[1], img.shape[0]
    raise MosaicError(
        f"{ws.path}: no frame of sensor {sensor!r} can be decoded to size a --hfov-deg camera"
    )


def mosaic_camera(
    ws: Any, sensor: str, frames: pd.DataFrame, hfov_deg: float | None, replace: bool
) -> Camera:
    """The camera model: the workspace's, unless `replace` (an estimated field of view) or
    the workspace has none; then a distortion-free K of `hfov_deg` on the first decodable
    frame's size."""
    cam: Camera | None = ws.cameras.get(sensor)
    if cam is not None and not replace:
        return cam
    if hfov_deg is None:
        raise MosaicError(
            f"{ws.path}: no intrinsics for sensor {sensor!r} (cameras/{sensor}.yaml is missing): give --hfov-deg (or --estimate-hfov) or ingest with --camera"
        )
    w, h = _first_frame_size(ws, frames, sensor)
    return Camera.from_hfov(sensor, w, h, hfov_deg)


#: An estimated field of view resting on fewer frame pairs than this is weak: a workspace
#: camera (given at ingest) is kept instead (each pair's GPS baseline is off by up to a
#: second of flight when capture times have whole seconds; the descent fixture's two pairs
#: gave 63 deg where its straight legs give 50).
MIN_HFOV_PAIRS = 5


def estimate_flight_hfov(
    ws: Any, frames: pd.DataFrame, local: LocalFrame, alt_m: F64
) -> tuple[float, int]:
    """HFOV (deg) from consecutive frames against the GPS track (nadir, ground at the origin),
    and the number of frame pairs it rests on. Frames are decoded one at a time."""
    ok = np.isfinite(frames["lat_deg"].to_numpy(float)) & np.isfinite(
        frames["lon_deg"].to_numpy(float)
    )
    ok &= np.isfinite(alt_m)
    rows = np.flatnonzero(ok)
    enu = local.enu_from_geodetic(
        frames["lat_deg"].to_numpy()[rows], frames["lon_deg"].to_numpy()[rows], alt_m[rows]
    )

    def images() -> Iterator[Img | None]:
        for i in rows.tolist():
            try:
                yield load_image(ws, str(frames["file"].iloc[i]))
            except ValueError:
                yield None  # unreadable: no pair across it

    hfov, n = estimate_hfov_deg(images(), enu)
    if not n:
        raise MosaicError(
            f"{ws.path}: cannot estimate the field of view: no consecutive frames overlap on a straight leg; give --hfov-deg"
        )
    warn(
        f"estimated horizontal field of view {hfov:.2f} deg from {n} frame pairs against the GPS track (nadir, flat ground at the origin assumed)"
    )
    return hfov, n


def open_flight(ws: Any, opts: MosaicOptions) -> MosaicFlight:
    """The sensor's frames, camera and output CRS (`MosaicError` when there is nothing to do).

    Takes the workspace and the options; returns the `MosaicFlight` every stage reads.
    """
    frames_all = ws.frames
    if not len(frames_all):
        raise MosaicError(f"{ws.path}: the workspace has no frames to mosaic")
    sensor = pick_sensor(ws, frames_all, opts.sensor)
    fr = (
        frames_all[frames_all["sensor"].astype(str) == sensor]
        .sort_values("t_ns", kind="stable")
        .reset_index(drop=True)
    )
    ws.check_frame_sources(fr)  # a moved workspace names its missing source before any work
    native16 = sensor_is_native16(ws, fr)
    if native16 and opts.compress == "jpeg":  # refused, not replaced: the user asked for JPEG
        raise UsageError(
            f"--compress jpeg: sensor {sensor!r} has 16-bit single-band frames, which JPEG cannot hold (use deflate)"
        )
    cal = as_calibration(opts.calibration)
    sc = cal.for_sensor(sensor) if cal is not None else SensorCalibration()
    if cal is not None:
        if sensor not in cal.sensors:
            warn(f"{cal.path or 'calibration'}: no entry for sensor {sensor!r}: not applied")
        if opts.assume_nadir and sc.yaw_bias_deg:
            warn(
                f"{cal.path or 'calibration'}: yaw_bias_deg not applied under --assume-nadir (the heading comes from the GPS track)"
            )
        fixed = ws.gimbal_fixed_rpy_deg
        fr = calibrated_frames(
            fr,
            ws.telemetry,
            sc,
            ws.alt_col,
            float(ws.manifest.get("max_gap_s", 1.0)),
            None if fixed is None else quat_from_zyx_deg(*fixed),
        )
    local = ws.local_frame()
    alt_m = ws.ellipsoidal_alt_m(fr)
    hfov, replace_cam = opts.hfov_deg, False
    if opts.estimate_hfov:
        hfov, n_pairs = estimate_flight_hfov(ws, fr, local, alt_m)
        replace_cam = True
        given = ws.cameras.get(sensor)
        if n_pairs < MIN_HFOV_PAIRS and given is not None:
            replace_cam = False
            given_deg = math.degrees(2 * math.atan(given.width_px / (2 * given.fx)))
            warn(
                f"--estimate-hfov: {n_pairs} frame pair(s) are too few (at least {MIN_HFOV_PAIRS}): "
                f"the workspace's camera for {sensor!r} is kept (horizontal field of view {given_deg:.2f} deg)"
            )
    cam = sc.camera(mosaic_camera(ws, sensor, fr, hfov, replace=replace_cam))
    crs = output_crs(local.lat0_deg, local.lon0_deg, opts.crs)
    return MosaicFlight(ws, sensor, fr, cam, local, crs, lonlat_to(crs), alt_m, sc, native16)


# ------------------------------------------------------------- intrinsics from the track


def estimate_hfov_deg(
    images: Iterable[Img | None],
    enu_m: F64,
    ground_up_m: float = 0.0,
    *,
    min_baseline_m: float = 3.0,
    work_px: int = 1280,
) -> tuple[float, int]:
    """Horizontal field of view of a nadir camera from consecutive frames and their GPS track.

    For each consecutive pair, ORB + ratio-test matches give a RANSAC similarity; the image
    centre moves by ``s`` pixels while the GPS moves ``d`` metres at height ``h`` above the
    ground plane, so the ground sample distance is ``d / s`` and the field of view
    ``2 atan(W gsd / 2 h)``. Pairs that turn (> 10 deg) or change scale (> 3 %) or barely move
    are left out; the median of the rest is returned with their count (NaN, 0 when none).
    It assumes a distortion-free nadir camera and flat ground at ``ground_up_m``; capture
    times known to 1 s make single pairs poor, the median over many good.
    """
    orb = cv2.ORB_create(nfeatures=3000)  # type: ignore[attr-defined]
    bf = cv2.BFMatcher(cv2.NORM_HAMMING)
    est: list[float] = []
    prev = None
    for n, img in enumerate(images):
        if img is None:  # an unreadable frame: no pair across it
            prev = None
            continue
        gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if img.ndim == 3 else img
        s = min(1.0, work_px / max(gray.shape))
        small = cv2.resize(gray, None, fx=s, fy=s, interpolation=cv2.INTER_AREA) if s < 1 else gray
        kp, desc = orb.detectAndCompute(small, None)
        cur = (kp, desc, s, gray.shape)
        if prev is not None and desc is not None and prev[1] is not None:
            knn = bf.knnMatch(prev[1], desc, k=2)
            good = [m[0] for m in knn if len(m) == 2 and m[0].distance < 0.8 * m[1].distance]
            if len(good) >= 20:
                a = np.array([prev[0][m.queryIdx].pt for m in good], dtype=np.float32)
                b = np.array([kp[m.trainIdx].pt for m in good], dtype=np.float32)
                A, inl = cv2.estimateAffinePartial2D(
                    a, b, method=cv2.RANSAC, ransacReprojThreshold=3.0
                )
                d = float(np.hypot(*(enu_m[n, :2] - enu_m[n - 1, :2])))
                h = float(0.5 * (enu_m[n, 2] + enu_m[n - 1, 2]) - ground_up_m)
                if A is not None and int(inl.sum()) >= 20 and d >= min_baseline_m and h > 0:
                    scale = math.hypot(A[0, 0], A[1, 0])
                    rot = math.degrees(math.atan2(A[1, 0], A[0, 0]))
                    hh, ww = small.shape
                    c = np.array([ww / 2.0, hh / 2.0])
                    shift_px = float(np.linalg.norm(A[:, :2] @ c + A[:, 2] - c)) / s
                    if abs(rot) < 10.0 and abs(scale - 1.0) < 0.03 and shift_px > 5:
                        gsd = d / shift_px
                        est.append(math.degrees(2 * math.atan(gray.shape[1] * gsd / (2 * h))))
        prev = cur
    if not est:
        return math.nan, 0
    return float(np.median(est)), len(est)


# ------------------------------------------------------------------- undistorted frames


class Undistorter:
    """Remaps raw frames of one camera to the distortion-free pinhole with the same K."""

    def __init__(self, cam: Camera) -> None:
        self.cam = cam
        self.maps: tuple[Any, Any] | None = None
        self._valid: tuple[tuple[int, ...], Img] | None = None  # (image shape, mask)
        if cam.has_distortion:
            d = np.asarray(cam.dist, dtype=np.float64).ravel()
            self.maps = cv2.initUndistortRectifyMap(
                cam.K, d, None, cam.K, (cam.width_px, cam.height_px), cv2.CV_32FC2
            )

    def __call__(self, img: Img) -> tuple[Img, Img]:
        """Undistorted image and its validity mask (255 where a raw pixel was sampled).

        The mask depends only on the maps and the image size: it is computed once per size
        and a copy handed out (callers modify it in place), one remap per frame saved."""
        if self.maps is None:
            return img, np.full(img.shape[:2], 255, np.uint8)
        m1, m2 = self.maps
        # A radiometric edge pixel must not be interpolated with the 0 beyond the image.
        edge = cv2.BORDER_REPLICATE if is_native16(img) else cv2.BORDER_CONSTANT
        out = cv2.remap(img, m1, m2, cv2.INTER_LINEAR, borderMode=edge)
        shape = img.shape[:2]
        if self._valid is None or self._valid[0] != shape:
            valid = cv2.remap(
                np.full(shape, 255, np.uint8),
                m1,
                m2,
                cv2.INTER_NEAREST,
                borderMode=cv2.BORDER_CONSTANT,
                borderValue=0,
            )
            self._valid = (shape, valid)
        return out, self._valid[1].copy()


def undistorted_loader(flight: MosaicFlight) -> Callable[[int], tuple[Img, Img]]:
    """A function row -> (undistorted image, validity mask); `ValueError` on a bad frame."""
    und = Undistorter(flight.cam)
    refs = flight.refs
    cam = flight.cam

    def decode(i: int) -> tuple[Img, Img]:
        img = (
            load_native16(flight.ws, refs[i]) if flight.native16 else load_image(flight.ws, refs[i])
        )
        if img.shape[:2] != (cam.height_px, cam.width_px):
            raise ValueError(
                f"image is {img.shape[1]}x{img.shape[0]} px, camera {flight.sensor!r} is {cam.width_px}x{cam.height_px}"
            )
        return und(img)

    return decode


#: The feather weight of a cache built without weights (`FrameCache`, ``weights=False``).
NO_WEIGHT = np.zeros((0, 0), np.float32)


def feather_weight(mask: Img) -> Img:
    """The feather weight of a footprint mask: distance to the footprint's edge *or the image
    border* (a frame whose footprint is the whole image has no zero pixel inside, and the
    transform alone would be flat), scaled to 1 at its maximum (float32)."""
    padded = cv2.copyMakeBorder(mask, 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=0)
    dist = cv2.distanceTransform(padded, cv2.DIST_L2, 3)[1:-1, 1:-1]
    dmax = float(dist.max()) or 1.0
    return (dist / dmax).astype(np.float32)


class FrameCache:
    """Decoded + undistorted frames with their footprint mask and feather weight (LRU).

    Only ``feather`` blending reads the weight: built with ``weights=False`` the cache
    stores `NO_WEIGHT` instead, which saves the distance transform and the float32 plane
    (4 of the 9 bytes a pixel of a cached frame), so twice as many frames fit in
    `max_bytes` and fewer are decoded again while blending.
    """

    def __init__(
        self,
        loader: Callable[[int], tuple[Img, Img]],
        fp: dict[int, F64],
        max_bytes: int = 512 * 2**20,
        weights: bool = True,
    ) -> None:
        self.loader = loader
        self.fp = fp
        self.max_bytes = max_bytes
        self.weights = weights
        self.items: OrderedDict[int, tuple[Img, Img, Img]] = OrderedDict()
        self.nbytes = 0
        # Registration decodes ahead in a worker thread: the dictionary is guarded, the
        # decoding itself (OpenCV, GIL released) is not.
        self.lock = threading.Lock()

    def get(self, key: int) -> tuple[Img, Img, Img]:
        """(image, footprint mask, feather weight) of row `key`, decoded on a miss."""
        with self.lock:
            if key in self.items:
                self.items.move_to_end(key)
                return self.items[key]
        img, valid = self.loader(key)
        mask = np.zeros(img.shape[:2], np.uint8)
        cv2.fillPoly(mask, [np.round((self.fp[key] + 0.5) * 16 - 8).astype(np.int32)], 255, shift=4)
        mask &= valid
        weight = feather_weight(mask) if self.weights else NO_WEIGHT
        item = (img, mask, weight)
        size = img.nbytes + mask.nbytes + weight.nbytes
        with self.lock:
            if key in self.items:
                return self.items[key]
            while self.items and self.nbytes + size > self.max_bytes:
                _, old = self.items.popitem(last=False)
                self.nbytes -= sum(a.nbytes for a in old)
            self.items[key] = item
            self.nbytes += size
        return item

    def clear(self) -> None:
        with self.lock:
            self.items.clear()
            self.nbytes = 0
