"""Multi-keyframe registration refinement (paper Section III-D).

Each accepted frame, in time order, is matched against the keyframes of a ring buffer
(capacity ``--keyframes``, default 60) that overlap its telemetry footprint; only the
``match_keyframes`` best-overlapping ones are matched (matching all of them costs N^2).
The matcher is an interface (`Matcher`: ``detect`` + ``match``): ORB + brute-force Hamming +
Lowe's ratio test by default, SIFT + FLANN as an option; a learned matcher plugs in the
same way.

Geometry of one refinement, in output-CRS metres (centred on the frame, so float32
RANSAC keeps its digits): a feature ``p_i`` of the incoming frame maps through its
telemetry homography to ``H_i(p_i)``; its match ``p_k`` in keyframe k maps through the
keyframe's *final* (anchor) homography to ``H_k(p_k)``. A tiered RANSAC fit ``T`` of
``H_i(p_i) -> H_k(p_k)`` accepts the simplest of similarity, affine, homography whose inlier
count is at least ``min_inliers`` and 90 % of the homography's; the refined mapping is
``T H_i``. It is rejected (telemetry kept) when the mean shift of the footprint corners
exceeds ``max_corner_shift_m``.

Features are detected on the undistorted frame, downscaled so that its long side is at most
``feature_px``; keypoints are stored in full-resolution undistorted pixels.
"""

from __future__ import annotations

import math
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Protocol

import cv2
import numpy as np
import shapely
from numpy.typing import NDArray
from shapely.geometry import Polygon

from uspi_batch.errors import MosaicError, UsageError
from uspi_batch.log import progress
from uspi_batch.mosaic.frames import FrameCache, MosaicFlight
from uspi_batch.mosaic.options import MosaicOptions
from uspi_batch.mosaic.project import ProjectedFrames, apply_h
from uspi_batch.mosaic.qa import SK_NO_ATTITUDE, SK_UNREADABLE, FrameTable
from uspi_batch.mosaic.radiometric import feature_gray

F64 = NDArray[np.float64]
_cv: Any = cv2  # OpenCV's stubs lack the feature factories
Img = NDArray[Any]  # images: uint8/float32, as OpenCV hands them back


@dataclass
class Features:
    """Keypoints (N, 2) in full-resolution undistorted pixels and their descriptors."""

    xy: F64
    desc: Img | None


class Matcher(Protocol):
    name: str

    def detect(self, gray: Img, mask: Img | None) -> Features: ...

    def match(self, a: Features, b: Features) -> tuple[NDArray[np.intp], NDArray[np.intp]]: ...


class OrbMatcher:
    """ORB + brute-force Hamming + Lowe's ratio test."""

    name = "orb"

    def __init__(self, n_features: int = 1500, ratio: float = 0.8, n_levels: int = 4) -> None:
        # 4 pyramid levels (1.2x apart), not ORB's 8: overlapping mosaic frames differ little
        # in scale, and keypoints from the coarse levels are localised to several pixels,
        # which the pose adjustment then reads as perspective (survey RMS 0.45 -> 0.37 m).
        self.orb = _cv.ORB_create(nfeatures=n_features, fastThreshold=10, nlevels=n_levels)
        self.bf = cv2.BFMatcher(cv2.NORM_HAMMING)
        self.ratio = ratio

    def detect(self, gray: Img, mask: Img | None) -> Features:
        kps, desc = self.orb.detectAndCompute(gray, mask)
        return Features(np.array([k.pt for k in kps], dtype=np.float64).reshape(-1, 2), desc)

    def match(self, a: Features, b: Features) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
        return _ratio_match(self.bf, a, b, self.ratio)


class SiftMatcher:
    """SIFT + FLANN (kd-trees) + Lowe's ratio test."""

    name = "sift"

    def __init__(self, n_features: int = 2000, ratio: float = 0.75) -> None:
        self.sift = _cv.SIFT_create(nfeatures=n_features)
        self.flann = cv2.FlannBasedMatcher({"algorithm": 1, "trees": 4}, {"checks": 64})
        self.ratio = ratio

    def detect(self, gray: Img, mask: Img | None) -> Features:
        kps, desc = self.sift.detectAndCompute(gray, mask)
        return Features(np.array([k.pt for k in kps], dtype=np.float64).reshape(-1, 2), desc)

    def match(self, a: Features, b: Features) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
        return _ratio_match(self.flann, a, b, self.ratio)


def _ratio_match(
    m: Any, a: Features, b: Features, ratio: float
) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    empty = np.zeros(0, np.intp)
    if a.desc is None or b.desc is None or len(a.xy) < 2 or len(b.xy) < 2:
        return empty, empty
    knn = m.knnMatch(a.desc, b.desc, k=2)
    ia, ib = [], []
    for pair in knn:
        if len(pair) == 2 and pair[0].distance < ratio * pair[1].distance:
            ia.append(pair[0].queryIdx)
            ib.append(pair[0].trainIdx)
    return np.asarray(ia, np.intp), np.asarray(ib, np.intp)


def _subset(f: Features, idx: NDArray[np.intp]) -> Features:
    return Features(f.xy[idx], None if f.desc is None else f.desc[idx])


def make_matcher(name: str, n_features: int | None = None) -> Matcher:
    if name == "orb":
        return OrbMatcher() if n_features is None else OrbMatcher(n_features=n_features)
    if name == "sift":
        return SiftMatcher() if n_features is None else SiftMatcher(n_features=n_features)
    raise UsageError(f"--matcher {name!r}: expected orb or sift")


def detect_features(matcher: Matcher, img: Img, mask: Img, feature_px: int) -> Features:
    """Features of an undistorted frame, inside its footprint mask, at a bounded size."""
    gray = feature_gray(img, mask)  # 8 bits: a 16-bit frame contrast-stretched
    s = min(1.0, feature_px / max(gray.shape))
    if s < 1.0:
        gray = cv2.resize(gray, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
        mask = cv2.resize(mask, (gray.shape[1], gray.shape[0]), interpolation=cv2.INTER_NEAREST)
    mask = cv2.erode(mask, np.ones((5, 5), np.uint8))
    f = matcher.detect(gray, mask)
    # Back to full-resolution pixel-centre coordinates.
    f.xy = (f.xy + 0.5) / s - 0.5
    return f


# ------------------------------------------------------------------------ tiered fit

MODELS = ("similarity", "affine", "homography")


#: OpenCV's RANSAC draws from a per-thread RNG whose state depends on every earlier call:
#: seeded before each fit, a mosaic is the same on every run.
RANSAC_SEED = 12345


def tiered_fit(
    src: F64, dst: F64, thr: float, min_inliers: int
) -> tuple[str, F64, NDArray[np.bool_]] | None:
    """Simplest of similarity / affine / homography that explains the matches.

    Returns (model, 3x3 transform, inlier mask) or None when even the homography has fewer
    than `min_inliers` inliers. `src`, `dst` should be centred (RANSAC runs in float32).
    """
    if len(src) < max(min_inliers, 4):
        return None
    cv2.setRNGSeed(RANSAC_SEED)  # one answer per input, whatever ran before
    s32, d32 = src.astype(np.float32), dst.astype(np.float32)
    fits: list[tuple[str, F64, NDArray[np.bool_]]] = []
    A, inl = cv2.estimateAffinePartial2D(
        s32, d32, method=cv2.RANSAC, ransacReprojThreshold=thr, maxIters=2000, confidence=0.995
    )
    if A is not None:
        fits.append(("similarity", np.vstack([A, [0, 0, 1]]), inl.ravel().astype(bool)))
    A, inl = cv2.estimateAffine2D(
        s32, d32, method=cv2.RANSAC, ransacReprojThreshold=thr, maxIters=2000, confidence=0.995
    )
    if A is not None:
        fits.append(("affine", np.vstack([A, [0, 0, 1]]), inl.ravel().astype(bool)))
    H, inl = cv2.findHomography(src, dst, cv2.RANSAC, thr, maxIters=2000, confidence=0.995)
    if H is not None:
        fits.append(("homography", H / H[2, 2], inl.ravel().astype(bool)))
    if not fits:
        return None
    best = max(int(f[2].sum()) for f in fits)
    for model, T, mask in fits:
        n = int(mask.sum())
        if n >= min_inliers and n >= 0.9 * best:
            # Polish on the inliers (least squares; RANSAC's model is from a minimal set).
            T = _polish(model, src[mask], dst[mask], T)
            return model, T, mask
    return None


def _polish(model: str, src: F64, dst: F64, T: F64) -> F64:
    if model == "homography":
        H, _ = cv2.findHomography(src, dst, 0)
        return T if H is None else H / H[2, 2]
    if model == "affine":
        X = np.c_[src, np.ones(len(src))]
        sol, *_ = np.linalg.lstsq(X, dst, rcond=None)
        return np.vstack([sol.T, [0, 0, 1]])
    # similarity: x' = a x - b y + tx, y' = b x + a y + ty
    n = len(src)
    M = np.zeros((2 * n, 4))
    M[0::2] = np.c_[src[:, 0], -src[:, 1], np.ones(n), np.zeros(n)]
    M[1::2] = np.c_[src[:, 1], src[:, 0], np.zeros(n), np.ones(n)]
    sol, *_ = np.linalg.lstsq(M, dst.reshape(-1), rcond=None)
    a, b, tx, ty = sol
    return np.array([[a, -b, tx], [b, a, ty], [0.0, 0.0, 1.0]])


def translate(o: F64) -> F64:
    return np.array([[1.0, 0.0, o[0]], [0.0, 1.0, o[1]], [0.0, 0.0, 1.0]])


def corner_shift_m(H_a: F64, H_b: F64, corners_px: F64) -> float:
    """Mean distance (CRS metres) between the corners mapped by two homographies."""
    return float(
        np.mean(np.linalg.norm(apply_h(H_a, corners_px) - apply_h(H_b, corners_px), axis=1))
    )


# ---------------------------------------------------------------- sequential pass


@dataclass
class PairMatches:
    """Inlier correspondences between frames i and k (full-res undistorted pixels)."""

    i: int
    k: int
    xy_i: F64
    xy_k: F64


@dataclass
class RefineResult:
    model: str = ""
    inliers: int = 0
    corner_shift_m: float = float("nan")
    status: str = "not_refined"  # refined | rejected_corner_shift | no_overlap | too_few_matches | first_frame
    keyframes: list[int] = field(default_factory=list)


@dataclass
class RefineSettings:
    keyframes: int = 60
    match_keyframes: int = 4
    max_corner_shift_m: float = 3.0
    min_inliers: int = 15
    ransac_px: float = 3.0
    feature_px: int = 1280
    max_matches_per_pair: int = 60


class SequentialRefiner:
    """The ring buffer of keyframes and the per-frame refinement."""

    def __init__(self, settings: RefineSettings) -> None:
        self.s = settings
        self.ring: deque[int] = deque(maxlen=max(1, settings.keyframes))
        self.features: dict[int, Features] = {}
        self.H: dict[int, F64] = {}  # final (anchor) mapping of accepted frames
        self.poly: dict[int, Polygon] = {}
        self.bound_m: dict[int, float] = {}  # how far each keyframe's corners may be off
        self.pairs: list[PairMatches] = []

    def refine(
        self,
        j: int,
        feats: Features,
        H_tel: F64,
        fp_px: F64,
        gsd_m: float,
        matcher: Matcher,
        match_keyframes: int | None = None,
        shift_bound_m: float = math.inf,
    ) -> tuple[F64, RefineResult]:
        """Refine frame j; it then joins the ring as a keyframe with its final mapping.

        `match_keyframes` overrides the settings' count for this frame (oblique frames match
        every overlapping keyframe: see `MosaicOptions.oblique_match_keyframes`).
        `shift_bound_m` is how far the frame's telemetry may be off on the ground
        (`ProjectedFrames.shift_bound_m`): a pair whose verified matches move a point further
        than the two frames' bounds together is aliasing (repeated or mirrored texture that
        RANSAC fits consistently), not a telemetry error, and is dropped.
        """
        res = RefineResult()
        fp_crs = apply_h(H_tel, fp_px)
        poly = Polygon(fp_crs).buffer(0)
        cands = []
        for k in self.ring:
            ov = poly.intersection(self.poly[k]).area
            if ov > 0.02 * poly.area:
                cands.append((ov, k))
        cands.sort(reverse=True)
        cands = cands[: self.s.match_keyframes if match_keyframes is None else match_keyframes]
        o = np.asarray(poly.centroid.coords[0])
        src_all, dst_all, found = [], [], []
        thr = self.s.ransac_px * gsd_m
        g_j = apply_h(H_tel, feats.xy)  # features on the ground, telemetry mapping
        margin = self.s.max_corner_shift_m + 2.0
        for _, k in cands:
            # Only features that can be in the overlap (with a margin for telemetry error)
            # are matched: a quarter of the work at half overlap, and fewer false matches.
            fk = self.features[k]
            g_k = apply_h(self.H[k], fk.xy)
            zone_j = self.poly[k].buffer(margin)
            zone_k = poly.buffer(margin)
            sj = np.flatnonzero(shapely.contains_xy(zone_j, g_j[:, 0], g_j[:, 1]))
            sk = np.flatnonzero(shapely.contains_xy(zone_k, g_k[:, 0], g_k[:, 1]))
            if len(sj) < self.s.min_inliers or len(sk) < self.s.min_inliers:
                continue
            ia, ib = matcher.match(_subset(feats, sj), _subset(fk, sk))
            ia, ib = sj[ia], sk[ib]
            if len(ia) < self.s.min_inliers:
                continue
            src = apply_h(H_tel, feats.xy[ia]) - o
            dst = apply_h(self.H[k], self.features[k].xy[ib]) - o
            # Per-pair outlier rejection (a homography: the most general model) so that the
            # pooled fit and the global adjustment see consistent pairs only. The threshold is
            # wide: telemetry errors are taken out by the fit, not by the threshold.
            cv2.setRNGSeed(RANSAC_SEED)  # the same pairs on every run (the RNG is per thread)
            H, inl = cv2.findHomography(src, dst, cv2.RANSAC, thr, maxIters=2000, confidence=0.995)
            if H is None or int(inl.sum()) < self.s.min_inliers:
                continue
            m = inl.ravel().astype(bool)
            gate = shift_bound_m + self.bound_m.get(k, math.inf)
            if float(np.linalg.norm(dst[m] - src[m], axis=1).max()) > gate:
                continue
            src_all.append(src[m])
            dst_all.append(dst[m])
            found.append((k, ia[m], ib[m]))
        H_out = H_tel
        if not self.ring:
            res.status = "first_frame"
        elif not cands:
            res.status = "no_overlap"
        elif not found:
            res.status = "too_few_matches"
        else:
            fit = tiered_fit(np.vstack(src_all), np.vstack(dst_all), thr, self.s.min_inliers)
            if fit is None:
                res.status = "too_few_matches"
            else:
                model, T, mask = fit
                H_ref = translate(o) @ T @ translate(-o) @ H_tel
                H_ref /= H_ref[2, 2]
                shift = corner_shift_m(H_ref, H_tel, fp_px)
                res.model, res.inliers, res.corner_shift_m = model, int(mask.sum()), shift
                res.keyframes = [k for k, _, _ in found]
                if shift > self.s.max_corner_shift_m:
                    res.status = "rejected_corner_shift"
                else:
                    res.status = "refined"
                    H_out = H_ref
                # The pairwise inliers are kept for the global adjustment either way: the
                # corner-shift bound judges the sequential result, whose anchor (the keyframe)
                # carries its own telemetry error; the adjustment weighs all frames at once.
                rng = np.random.default_rng(j)
                for k, ia, ib in found:
                    sel = np.arange(len(ia))
                    if len(sel) > self.s.max_matches_per_pair:
                        sel = rng.choice(sel, self.s.max_matches_per_pair, replace=False)
                    self.pairs.append(
                        PairMatches(j, k, feats.xy[ia[sel]], self.features[k].xy[ib[sel]])
                    )
        self.ring.append(j)
        self.features[j] = feats
        self.H[j] = H_out
        self.poly[j] = Polygon(apply_h(H_out, fp_px)).buffer(0)
        self.bound_m[j] = shift_bound_m
        # Features of frames that left the ring are no longer needed.
        for k in list(self.features):
            if k not in self.ring:
                del self.features[k]
                self.bound_m.pop(k, None)
                self.poly.pop(k, None)
                self.H.pop(k, None)
        return H_out, res


@dataclass
class Registration:
    """What the refine stage hands on.

    Attributes:
        H_seq: per accepted row, the sequential pass's mapping (undistorted px -> CRS m).
        pairs: the verified inlier matches between pairs of rows (for the adjustment).
    """

    H_seq: dict[int, F64]
    pairs: list[PairMatches]


_AHEAD = 3  # frames decoded and detected ahead of the sequential pass


def register_frames(
    flight: MosaicFlight,
    projected: ProjectedFrames,
    cache: FrameCache,
    opts: MosaicOptions,
    table: FrameTable,
) -> Registration:
    """Stage *refine*: sequential keyframe registration of the projected frames, in time order.

    Takes the projected frames, the frame cache (decoding and undistortion) and the options;
    returns each frame's sequential mapping and the verified pairwise matches. A frame that
    cannot be decoded is removed from ``projected.projs`` (``unreadable_image``, with the
    decoder's message as its refinement status). Raises `MosaicError` when no frame is left.
    """
    projs = projected.projs
    settings = RefineSettings(
        keyframes=opts.keyframes,
        match_keyframes=opts.match_keyframes,
        max_corner_shift_m=opts.max_corner_shift_m,
        feature_px=opts.feature_px,
        max_matches_per_pair=opts.matches_per_pair,
    )
    refiner = SequentialRefiner(settings)
    matcher = make_matcher(opts.matcher, opts.max_features) if opts.refine else None
    H_seq: dict[int, F64] = {}

    def prepare(i: int) -> Any:
        """Decode, undistort and detect (in a worker thread, ahead of the sequential pass)."""
        try:
            img, mask, _ = cache.get(i)
        except Exception as err:  # corrupt or missing frame: a QA row, not a crash
            return err
        return None if matcher is None else detect_features(matcher, img, mask, opts.feature_px)

    order = sorted(projs)
    ahead: deque[Future[Any]] = deque()
    with ThreadPoolExecutor(max_workers=1) as pool:
        for k in range(min(_AHEAD, len(order))):
            ahead.append(pool.submit(prepare, order[k]))
        for n_done, i in enumerate(progress(order, total=len(order), description="registering")):
            got = ahead.popleft().result()
            if n_done + _AHEAD < len(order):
                ahead.append(pool.submit(prepare, order[n_done + _AHEAD]))
            if isinstance(got, Exception):
                table.skip([i], SK_UNREADABLE)
                table.set([i], refinement_status=str(got)[:200])
                del projs[i]
                continue
            p = projs[i]
            if matcher is None:
                H_seq[i] = p.H_crs_from_px
                continue
            H_seq[i], res = refiner.refine(
                i,
                got,
                p.H_crs_from_px,
                p.footprint_px,
                p.gsd_m,
                matcher,
                match_keyframes=opts.oblique_match_keyframes if projected.oblique[i] else None,
                shift_bound_m=projected.shift_bound_m(i, opts.max_corner_shift_m),
            )
            table.set(
                [i], refinement_status=res.status, refinement_model=res.model, inliers=res.inliers
            )
    if not projs:
        counts = table.skip_counts()
        hint = (
            " (the telemetry has no attitude: use --assume-nadir)"
            if SK_NO_ATTITUDE in counts
            else ""
        )
        raise MosaicError(
            f"{flight.ws.path}: no usable frame of sensor {flight.sensor!r} for the mosaic (skipped: {counts}){hint}"
        )
    return Registration(H_seq, refiner.pairs)
