"""Heading sanity: the camera yaw the images imply, against the telemetry's (issue 12 item 7).

Conventions (docs/conventions.md; `geometry/rotations.py`):

- *Camera yaw* ``psi`` (deg, clockwise from north, like a heading): the azimuth of the image's
  *up* direction (camera ``-y``, OpenCV axes x right, y down, z forward) carried to the ground,
  i.e. the horizontal part of ``R_enu0_from_cam @ [0, -1, 0]``, ``atan2(E, N)``. A nadir camera
  on a level body with gimbal pitch -90 has the vehicle's heading as its camera yaw (image up
  = the nose; image right = the right wing, ``psi + 90``), and an oblique one the azimuth it
  looks along.
- A pixel vector ``(du, dv)`` of a nadir image points along ground azimuth
  ``psi + atan2(du, -dv)``: image up is ``psi``, image right ``psi + 90`` (seen from above the
  image is not mirrored).
- Between frames a and b (nadir, similar attitude), the ground point under b's principal
  point is found in a's pixels through the RANSAC similarity of their matches (``q =
  A^-1 (c - t)`` for ``p_b = A p_a + t``): ``q - c`` is the camera's motion in a's image axes,
  with image azimuth ``phi = atan2(q_u - c_u, -(q_v - c_v))``. The GPS displacement between
  the two frames (ENU) has azimuth ``alpha = atan2(dE, dN)``. Both are the same ground
  direction, so the camera yaw the images imply is ``psi_img = alpha - phi``.
- The discrepancy is ``psi_img - psi_tel`` wrapped to (-180, 180]: positive when the images
  say the camera is turned clockwise of what the telemetry says.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from uspi_batch.geometry.camera import Camera
from uspi_batch.geometry.geolocate import CameraPose
from uspi_batch.log import warn
from uspi_batch.mosaic.frames import MosaicFlight, load_image
from uspi_batch.mosaic.options import MosaicOptions
from uspi_batch.mosaic.project import heading_from_track, poses_for_frames
from uspi_batch.mosaic.qa import FrameTable
from uspi_batch.mosaic.refine import RANSAC_SEED, Features, Matcher, make_matcher

F64 = NDArray[np.float64]
Img = NDArray[Any]

#: A discrepancy beyond this (deg), consistent over the pairs, is warned about.
WARN_DEG = 10.0
#: ``auto`` replaces the telemetry's camera yaw only beyond this (deg) ...
AUTO_DEG = 20.0
#: ... and with at least this many pairs.
AUTO_MIN_PAIRS = 8
#: Fewer measured pairs than this say nothing.
MIN_PAIRS = 5
#: Consistent: the pairs' robust spread (1.4826 MAD, deg) is at most this.
MAX_SPREAD_DEG = 15.0
#: Frames whose optical axis is less than this below the horizon are not measured (the
#: mosaic's `MosaicOptions.oblique_depression_deg`): an oblique view's motion is a zoom.
NADIR_DEG = 60.0
#: Fewer RANSAC-similarity inliers than this and a pair is left out.
MIN_INLIERS = 15


def wrap_deg(a: Any) -> Any:
    """Angles wrapped to (-180, 180]."""
    return -((-np.asarray(a, dtype=np.float64) + 180.0) % 360.0 - 180.0)


def camera_yaw_deg(R_enu_from_cam: F64) -> F64:
    """Camera yaw (deg, clockwise from north) of (N, 3, 3) rotations: azimuth of image up."""
    up = -np.asarray(R_enu_from_cam, dtype=np.float64)[..., :, 1]
    return np.degrees(np.arctan2(up[..., 0], up[..., 1]))


def optical_depression_deg(R_enu_from_cam: F64) -> F64:
    """How far below the horizon the optical axis points (deg; 90 = straight down)."""
    z_up = np.asarray(R_enu_from_cam, dtype=np.float64)[..., 2, 2]
    return np.degrees(np.arcsin(np.clip(-z_up, -1.0, 1.0)))


def implied_camera_yaw_deg(A: F64, principal_px: F64, d_enu_m: F64) -> float:
    """The camera yaw a pair implies (module docstring): ``alpha - phi``.

    `A`: the 2x3 similarity ``p_b = A[:, :2] p_a + A[:, 2]`` of frame a's pixels to frame b's;
    `principal_px`: the principal point (same pixel scale); `d_enu_m`: b's position minus a's.
    """
    L, t = A[:, :2], A[:, 2]
    c = np.asarray(principal_px, dtype=np.float64)
    q = np.linalg.solve(L, c - t)  # where a sees the ground b has at its principal point
    du, dv = q - c
    phi = math.degrees(math.atan2(du, -dv))
    alpha = math.degrees(math.atan2(d_enu_m[0], d_enu_m[1]))
    return float(wrap_deg(alpha - phi))


def circular_median_deg(x: F64) -> tuple[float, float]:
    """Median and robust spread (1.4826 x median absolute deviation) of angles (deg)."""
    x = np.asarray(x, dtype=np.float64)
    r = np.radians(x)
    centre = math.degrees(math.atan2(np.sin(r).mean(), np.cos(r).mean()))
    med = float(wrap_deg(centre + np.median(wrap_deg(x - centre))))
    spread = 1.4826 * float(np.median(np.abs(wrap_deg(x - med))))
    return med, spread


def plan_pairs(
    enu_m: F64,
    short_side_m: F64 | None,
    max_pairs: int,
    min_baseline_m: float,
) -> list[tuple[int, int]]:
    """Pairs (a, b) of rows, in time order, to measure: a bounded, evenly spread sample.

    Each pair's second frame is the first one whose path from a is at least
    ``max(min_baseline_m, 0.25 x the footprint's short side)`` (a long baseline makes the
    GPS error small against it; 75 % overlap is left to match); the pair is kept if the
    straight baseline is at least 80 % of the path (no turn between them) and at most 0.7 of
    the short side (overlap left to match). `short_side_m` None: no upper bound.
    """
    n = len(enu_m)
    if n < 2:
        return []
    steps = np.linalg.norm(np.diff(enu_m[:, :2], axis=0), axis=1)
    path = np.r_[0.0, np.cumsum(steps)]
    pairs: list[tuple[int, int]] = []
    for a in range(n - 1):
        side = math.inf if short_side_m is None else float(short_side_m[a])
        want = max(min_baseline_m, 0.25 * side) if math.isfinite(side) else min_baseline_m
        b = int(np.searchsorted(path, path[a] + want))
        if b >= n:
            break
        base = float(np.linalg.norm(enu_m[b, :2] - enu_m[a, :2]))
        if base >= 0.8 * (path[b] - path[a]) and base <= 0.7 * side:
            pairs.append((a, b))
    if len(pairs) > max_pairs:
        pick = np.unique(np.round(np.linspace(0, len(pairs) - 1, max_pairs)).astype(int))
        pairs = [pairs[k] for k in pick]
    return pairs


@dataclass
class HeadingCheck:
    """What the images say of the camera yaw.

    Attributes:
        against: what the telemetry yaw is (``attitude``: recorded attitude and gimbal;
            ``track``: the GPS track's heading, the nadir assumption).
        tried: pairs sampled; per_pair_deg: the discrepancy of each measured pair.
        discrepancy_deg: the median discrepancy (NaN when fewer than `MIN_PAIRS`);
            spread_deg: the pairs' robust spread.
    """

    against: str
    tried: int = 0
    per_pair_deg: list[float] = field(default_factory=list)
    discrepancy_deg: float = math.nan
    spread_deg: float = math.nan

    @property
    def pairs(self) -> int:
        return len(self.per_pair_deg)

    @property
    def consistent(self) -> bool:
        return self.pairs >= MIN_PAIRS and self.spread_deg <= MAX_SPREAD_DEG

    @property
    def warn(self) -> bool:
        return self.consistent and abs(self.discrepancy_deg) > WARN_DEG

    @property
    def strong(self) -> bool:
        """What ``--heading-from auto`` switches on."""
        return (
            self.pairs >= AUTO_MIN_PAIRS
            and self.spread_deg <= MAX_SPREAD_DEG
            and abs(self.discrepancy_deg) > AUTO_DEG
        )

    def as_dict(self) -> dict[str, Any]:
        return {
            "against": self.against,
            "discrepancy_deg": self.discrepancy_deg,
            "spread_deg": self.spread_deg,
            "pairs": self.pairs,
            "tried": self.tried,
            "warning": self.warn,
            "auto_takes_images": self.strong,
        }

    def message(self, sensor: str) -> str:
        """One line: the figure, the pairs, and what it means."""
        what = "recorded attitude + gimbal" if self.against == "attitude" else "GPS track"
        return (
            f"{sensor}: the images move along a camera yaw {self.discrepancy_deg:+.1f} deg from "
            f"the {what}'s (median of {self.pairs} frame pairs, spread {self.spread_deg:.1f} deg)"
        )


def small_gray(img: Img, work_px: int) -> tuple[Img, float]:
    """A frame as 8-bit grey, at most `work_px` on its long side, and the scale applied."""
    gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if img.ndim == 3 else img
    s = min(1.0, work_px / max(gray.shape))
    if s < 1.0:
        gray = cv2.resize(gray, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
    return gray, s


def ransac_similarity(
    fa: Features,
    fb: Features,
    matcher: Matcher,
    min_inliers: int = MIN_INLIERS,
    min_fraction: float = 0.0,
    max_turn_deg: float = math.inf,
) -> F64 | None:
    """RANSAC similarity (2x3) of a's keypoints to b's, or None with fewer than
    ``max(min_inliers, min_fraction x matches)`` inliers or a turn beyond `max_turn_deg`."""
    ia, ib = matcher.match(fa, fb)
    if len(ia) < min_inliers:
        return None
    cv2.setRNGSeed(RANSAC_SEED)
    A, inl = cv2.estimateAffinePartial2D(
        fa.xy[ia].astype(np.float32),
        fb.xy[ib].astype(np.float32),
        method=cv2.RANSAC,
        ransacReprojThreshold=3.0,
        maxIters=2000,
        confidence=0.995,
    )
    n_in = 0 if A is None else int(inl.sum())
    if A is None or n_in < max(min_inliers, min_fraction * len(ia)):
        return None
    if abs(math.degrees(math.atan2(A[1, 0], A[0, 0]))) > max_turn_deg:
        return None
    return np.asarray(A, dtype=np.float64)


def pair_similarity(fa: Features, fb: Features, matcher: Matcher) -> F64 | None:
    """The heading check's pair: at least `MIN_INLIERS`, and a turn of more than 30 deg
    between two overlapping frames is a bad fit, not a flight."""
    return ransac_similarity(fa, fb, matcher, MIN_INLIERS, max_turn_deg=30.0)


def measure_heading(
    load: Callable[[int], Img],
    enu_m: F64,
    yaw_tel_deg: F64,
    principal_px: F64,
    against: str,
    *,
    short_side_m: F64 | None = None,
    max_pairs: int = 40,
    work_px: int = 800,
    min_baseline_m: float = 5.0,
) -> HeadingCheck:
    """Measure the discrepancy over a bounded sample of frame pairs (module docstring).

    `load(row)` returns a frame (BGR or grey; `ValueError` when unreadable: the pair is left
    out); `enu_m` (N, 3) the frames' positions, `yaw_tel_deg` (N,) the telemetry's camera yaw,
    `principal_px` the principal point in full-resolution pixels, rows in time order.
    """
    pairs = plan_pairs(np.asarray(enu_m, np.float64), short_side_m, max_pairs, min_baseline_m)
    check = HeadingCheck(against, tried=len(pairs))
    matcher = make_matcher("orb", 1500)
    feats: dict[int, tuple[Features, float] | None] = {}

    def features(i: int) -> tuple[Features, float] | None:
        if i not in feats:
            try:
                gray, s = small_gray(load(i), work_px)
            except ValueError:
                feats[i] = None
            else:
                feats[i] = (matcher.detect(gray, None), s)
        return feats[i]

    out = []
    for a, b in pairs:
        fa, fb = features(a), features(b)
        if fa is None or fb is None:
            continue
        A = pair_similarity(fa[0], fb[0], matcher)
        if A is None:
            continue
        yaw = implied_camera_yaw_deg(A, np.asarray(principal_px) * fa[1], enu_m[b] - enu_m[a])
        out.append(float(wrap_deg(yaw - yaw_tel_deg[a])))
        for k in [k for k in feats if k < a]:  # pairs go forward in time: drop what is behind
            del feats[k]
    check.per_pair_deg = out
    if len(out) >= MIN_PAIRS:
        check.discrepancy_deg, check.spread_deg = circular_median_deg(np.asarray(out))
    return check


#: The chain of consecutive frames: at most this many frames (a dense video is sampled evenly).
CHAIN_MAX_NODES = 400
#: A link between consecutive frames needs this many RANSAC-similarity inliers ...
CHAIN_MIN_INLIERS = 20
#: ... and this fraction of the ratio-tested matches (a turn of any size is allowed, so a
#: false fit must be ruled out by support, not by its angle).
CHAIN_MIN_INLIER_FRACTION = 0.2


@dataclass
class HeadingChain:
    """The camera yaw of every frame from the images (GPS-only flights, `chain_headings`).

    Attributes:
        yaw_deg: per input row, the camera yaw (deg, clockwise from north) the images give,
            NaN where they give none (the track's heading is kept there).
        nodes: frames decoded for the chain; links: consecutive pairs matched (their relative
            turn measured); anchors: pairs whose motion along the GPS track measured an
            absolute yaw (tried: pairs planned; per_anchor_deg: each anchor's yaw minus the
            track's, what `HeadingCheck` reports); components: runs of linked frames; anchored: frames whose yaw comes
            from their own run's anchors (the rest: the track plus the nearest anchor's
            discrepancy).
    """

    yaw_deg: F64
    tried: int = 0
    per_anchor_deg: list[float] = field(default_factory=list)
    nodes: int = 0
    links: int = 0
    anchors: int = 0
    components: int = 0
    anchored: int = 0

    def as_dict(self) -> dict[str, int]:
        return {
            "nodes": self.nodes,
            "links": self.links,
            "anchors": self.anchors,
            "components": self.components,
            "anchored": self.anchored,
        }


def link_similarity(fa: Features, fb: Features, matcher: Matcher) -> F64 | None:
    """A chain link: any turn, so the support must be strong (`CHAIN_MIN_INLIERS`,
    `CHAIN_MIN_INLIER_FRACTION`)."""
    return ransac_similarity(
        fa, fb, matcher, CHAIN_MIN_INLIERS, min_fraction=CHAIN_MIN_INLIER_FRACTION
    )


def similarity_turn_deg(A: F64) -> float:
    """The turn (deg) of a similarity ``p_b = A p_a``: positive clockwise on the screen
    (image v points down), so the camera's yaw *decreases* by it: ``psi_b = psi_a - turn``
    (a ground direction at image azimuth ``phi_a`` in a is at ``phi_a + turn`` in b)."""
    return math.degrees(math.atan2(A[1, 0], A[0, 0]))


def chain_headings(
    load: Callable[[int], Img],
    t_ns: NDArray[np.int64],
    enu_m: F64,
    yaw_track_deg: F64,
    principal_px: F64,
    *,
    short_side_m: F64 | None = None,
    max_nodes: int = CHAIN_MAX_NODES,
    work_px: int = 800,
    min_baseline_m: float = 5.0,
) -> HeadingChain:
    """Every frame's camera yaw from the images, where the telemetry has no heading.

    Under ``--assume-nadir`` the camera yaw is a guess (the GPS track's heading): wrong when a
    multirotor flies sideways or crabs, meaningless while it hovers, turns on the spot or
    descends. The images measure it: consecutive frames (in time order; at most `max_nodes`,
    sampled evenly) are matched and their similarity's turn chains their yaws
    (``psi_b = psi_a - turn``, any size of turn); pairs with a baseline along the GPS track
    (`plan_pairs`) give absolute yaws (`implied_camera_yaw_deg`). Each run of linked frames
    takes the circular median of its anchors minus its chained turns as its constant; a run
    whose anchors disagree by more than `MAX_SPREAD_DEG` (a false link, or drift) is treated
    as unanchored. Unanchored frames take the track's heading plus the discrepancy of the
    nearest anchor in time (the crab angle of the leg they fly); with no anchor at all the
    chain says nothing (NaN). Rows between sampled nodes take the nearest node's yaw.
    """
    n = len(t_ns)
    out = HeadingChain(np.full(n, np.nan))
    if n < 2:
        return out
    nodes = np.unique(np.round(np.linspace(0, n - 1, min(n, max_nodes))).astype(int))
    out.nodes = len(nodes)
    matcher = make_matcher("orb", 1500)
    feats: dict[int, tuple[Features, float] | None] = {}

    def features(i: int) -> tuple[Features, float] | None:
        if i not in feats:
            try:
                gray, s = small_gray(load(int(nodes[i])), work_px)
            except ValueError:
                feats[i] = None
            else:
                feats[i] = (matcher.detect(gray, None), s)
        return feats[i]

    enu = np.asarray(enu_m, np.float64)[nodes]
    side = None if short_side_m is None else np.asarray(short_side_m, np.float64)[nodes]
    anchor_pairs = plan_pairs(enu, side, len(nodes), min_baseline_m)
    out.tried = len(anchor_pairs)
    want: dict[int, list[int]] = {}
    for a, b in anchor_pairs:
        want.setdefault(a, []).append(b)
    turn = np.full(len(nodes) - 1, np.nan)  # link k: node k -> k + 1
    anchor_at: dict[int, float] = {}  # node -> absolute yaw measured from its motion
    c = np.asarray(principal_px, np.float64)
    for k in range(len(nodes)):
        fk = features(k)
        targets = sorted(set(want.get(k, [])) | ({k + 1} if k + 1 < len(nodes) else set()))
        for b in targets:
            fb = features(b)
            if fk is None or fb is None:
                continue
            A = link_similarity(fk[0], fb[0], matcher)
            if A is None:
                continue
            if b == k + 1:
                turn[k] = similarity_turn_deg(A)
            if b in want.get(k, []):
                anchor_at[k] = implied_camera_yaw_deg(A, c * fk[1], enu[b] - enu[k])
        for j in [j for j in feats if j < k]:  # links go forward in time: drop what is behind
            del feats[j]
    linked = np.isfinite(turn)
    out.links, out.anchors = int(linked.sum()), len(anchor_at)
    if not anchor_at:
        return out
    # Runs of linked nodes and, in each, the chained yaw relative to its first node.
    comp = np.r_[0, np.cumsum(~linked)]
    cum = np.r_[0.0, np.cumsum(-np.nan_to_num(turn))]
    cum -= cum[np.r_[0, np.flatnonzero(~linked) + 1]][comp]
    out.components = int(comp[-1]) + 1
    track = np.asarray(yaw_track_deg, np.float64)[nodes]
    yaw = np.full(len(nodes), np.nan)
    a_nodes = np.array(sorted(anchor_at))
    a_yaw = np.array([anchor_at[k] for k in a_nodes])
    disc = wrap_deg(a_yaw - track[a_nodes])
    out.per_anchor_deg = [float(d) for d in disc]
    for cid in np.unique(comp[a_nodes]):
        ks = a_nodes[comp[a_nodes] == cid]
        consts = a_yaw[comp[a_nodes] == cid] - cum[ks]
        med, spread = circular_median_deg(consts) if len(consts) > 1 else (float(consts[0]), 0.0)
        if spread <= MAX_SPREAD_DEG:
            sel = comp == cid
            yaw[sel] = wrap_deg(med + cum[sel])
    out.anchored = int(np.isfinite(yaw).sum())
    # The rest: the track plus the nearest anchor's discrepancy (in time).
    t_nodes = np.asarray(t_ns, np.int64)[nodes]
    rest = np.flatnonzero(~np.isfinite(yaw))
    if len(rest):
        t_a = t_nodes[a_nodes]
        near = np.abs(t_nodes[rest][:, None] - t_a[None, :]).argmin(axis=1)
        yaw[rest] = wrap_deg(track[rest] + disc[near])
    # Every row: its nearest node's yaw (rows are nodes unless the flight was sampled).
    t_all = np.asarray(t_ns, np.int64)
    pos = np.clip(np.searchsorted(t_nodes, t_all), 1, len(nodes) - 1)
    left = np.abs(t_all - t_nodes[pos - 1]) <= np.abs(t_nodes[pos] - t_all)
    out.yaw_deg = yaw[np.where(left, pos - 1, pos)]
    return out


def rotate_camera_yaw(pose: CameraPose, offset_deg: float | F64) -> CameraPose:
    """The poses with every camera turned `offset_deg` clockwise about the vertical (seen from
    above; ENU up at the origin, which at a flight's reach is the local vertical to < 0.01 deg).
    `offset_deg`: one turn for all, or one per row (NaN: that row is left as it is)."""
    R = np.asarray(pose.R_enu0_from_cam, dtype=np.float64)
    off = np.broadcast_to(np.nan_to_num(np.asarray(offset_deg, np.float64)), (len(R),))
    a = np.radians(-off)  # clockwise in azimuth = negative about ENU up
    Q = np.zeros((len(R), 3, 3))
    Q[:, 0, 0], Q[:, 0, 1], Q[:, 1, 0], Q[:, 1, 1] = np.cos(a), -np.sin(a), np.sin(a), np.cos(a)
    Q[:, 2, 2] = 1.0
    R_new = Q @ R
    # The same turn in the camera's own axes, so the ECEF and NED rotations stay consistent.
    turn = np.einsum("nji,njk,nkl->nil", R, Q, R)
    return replace(
        pose,
        R_enu0_from_cam=R_new,
        R_ecef_from_cam=np.asarray(pose.R_ecef_from_cam) @ turn,
        R_ned_from_cam=np.asarray(pose.R_ned_from_cam) @ turn,
    )


def short_side_m(cam: Camera, height_m: F64) -> F64:
    """The footprint's short side (m) of a nadir camera `height_m` above the ground."""
    return np.asarray(height_m, np.float64) * min(cam.width_px, cam.height_px) / cam.fx


def _loader(ws: Any, refs: NDArray[np.object_]) -> Callable[[int], Img]:
    """row k -> the k-th of `refs` decoded (8-bit BGR)."""
    return lambda k: load_image(ws, str(refs[k]))


#: ``auto`` takes the chain's yaws on a GPS-only flight with at least this many anchors.
CHAIN_AUTO_MIN_ANCHORS = 3


@dataclass
class HeadingTurn:
    """What the heading stage does to the telemetry poses (and again after a clock shift).

    Attributes:
        offset_deg: one clockwise turn of every camera (a recorded attitude the images
            contradict: a constant error).
        yaw_deg: per row, the camera yaw to set (the images' chain on a GPS-only flight; NaN:
            the row keeps the track's heading). Absolute, so that poses redone from the track
            at another clock offset get the same yaws.
        chain: the chain's figures for the summary (empty when no chain ran).
    """

    offset_deg: float = 0.0
    yaw_deg: F64 | None = None
    chain: dict[str, int] = field(default_factory=dict)

    def __bool__(self) -> bool:
        return bool(self.offset_deg) or self.yaw_deg is not None

    def apply(self, pose: CameraPose) -> CameraPose:
        """The poses turned (a copy; `pose` itself is left alone)."""
        if self.yaw_deg is not None:
            now = camera_yaw_deg(np.asarray(pose.R_enu0_from_cam, np.float64))
            return rotate_camera_yaw(pose, wrap_deg(self.yaw_deg - now))
        return rotate_camera_yaw(pose, self.offset_deg) if self.offset_deg else pose

    def applied_deg(self, pose: CameraPose) -> float:
        """The summary's figure: the constant turn, or the chain's median turn of `pose`."""
        if self.yaw_deg is None:
            return self.offset_deg
        now = camera_yaw_deg(np.asarray(pose.R_enu0_from_cam, np.float64))
        d = wrap_deg(self.yaw_deg - now)
        d = d[np.isfinite(d)]
        return circular_median_deg(d)[0] if len(d) else 0.0


def check_heading(
    flight: MosaicFlight,
    opts: MosaicOptions,
    table: FrameTable,
    pose: CameraPose,
    why: NDArray[np.object_],
) -> tuple[HeadingCheck, HeadingTurn]:
    """Stage *heading*: the images' camera yaw against the telemetry's, and what to apply.

    Measured on the usable near-nadir rows (optical axis at least
    ``opts.oblique_depression_deg`` below the horizon: an oblique view's image motion is a
    zoom, not a translation) in time order. Against a recorded attitude: the turn is the
    median discrepancy under ``--heading-from images``, or ``auto`` on a strong one
    (`HeadingCheck.strong`), else none. Against the GPS track (``--assume-nadir``, where the
    heading is a guess): under ``images`` and ``auto`` every frame's yaw comes from the chain
    of the images (`chain_headings`; ``auto`` needs `CHAIN_AUTO_MIN_ANCHORS` anchors), and the
    check's figures are the chain's anchors. Warns (one line, the figure and the pairs) when
    the discrepancy is consistent and beyond `WARN_DEG`.
    """
    R = np.asarray(pose.R_enu0_from_cam, np.float64)
    usable = np.zeros(flight.n, bool)
    usable[table.usable()] = True
    rows = np.flatnonzero(
        usable & (why == "") & (optical_depression_deg(R) >= opts.oblique_depression_deg)
    )
    against = "track" if opts.assume_nadir else "attitude"
    enu = np.asarray(pose.enu0_m, np.float64)[rows]
    chosen = opts.heading_from
    load = _loader(flight.ws, flight.refs[rows])
    principal = np.array([flight.cam.cx, flight.cam.cy])
    side = short_side_m(flight.cam, enu[:, 2])
    if against == "track" and chosen != "telemetry":
        return _chain_turn(flight, chosen, rows, R, enu, load, principal, side)
    check = measure_heading(
        load, enu, camera_yaw_deg(R[rows]), principal, against, short_side_m=side
    )
    if check.pairs < MIN_PAIRS:
        if chosen == "images":
            warn(
                f"--heading-from images: {check.pairs} of {check.tried} frame pairs measured (at least {MIN_PAIRS} needed): the telemetry's heading is kept"
            )
        return check, HeadingTurn()
    use = chosen == "images" or (chosen == "auto" and check.strong)
    line = check.message(flight.sensor)
    if use and not check.consistent:
        warn(f"{line}: not consistent over the pairs: the telemetry's heading is kept")
        return check, HeadingTurn()
    if use:
        warn(
            f"{line}: every camera turned by {check.discrepancy_deg:+.1f} deg (--heading-from {chosen})"
        )
        return check, HeadingTurn(offset_deg=check.discrepancy_deg)
    if check.warn:
        warn(
            f"{line}: telemetry kept (--heading-from {chosen}); --heading-from images turns every camera by {check.discrepancy_deg:+.1f} deg"
        )
    return check, HeadingTurn()


def _chain_turn(
    flight: MosaicFlight,
    chosen: str,
    rows: NDArray[np.intp],
    R: F64,
    enu: F64,
    load: Callable[[int], Img],
    principal: F64,
    side: F64,
) -> tuple[HeadingCheck, HeadingTurn]:
    """`check_heading` on a GPS-only flight: every frame's yaw from the chain of the images."""
    t = flight.frames["t_ns"].to_numpy(np.int64)[rows]
    yaw_track = camera_yaw_deg(R[rows])
    chain = chain_headings(load, t, enu, yaw_track, principal, short_side_m=side)
    check = HeadingCheck("track", tried=chain.tried, per_pair_deg=chain.per_anchor_deg)
    if check.pairs >= MIN_PAIRS:
        check.discrepancy_deg, check.spread_deg = circular_median_deg(
            np.asarray(check.per_pair_deg)
        )
    need = 1 if chosen == "images" else CHAIN_AUTO_MIN_ANCHORS
    if chain.anchors < need:
        if chosen == "images":
            warn(
                f"--heading-from images: {chain.anchors} of {chain.tried} frame pairs measured a "
                "heading along the GPS track: the track's heading is kept"
            )
        return check, HeadingTurn(chain=chain.as_dict())
    yaw = np.full(flight.n, np.nan)
    yaw[rows] = chain.yaw_deg
    d = wrap_deg(chain.yaw_deg - yaw_track)
    d = d[np.isfinite(d)]
    warn(
        f"{flight.sensor}: camera yaw from the images (--heading-from {chosen}; the GPS track's "
        f"heading is a guess): {len(d)} frames, turned by a median {circular_median_deg(d)[0]:+.1f} "
        f"deg, at most {np.abs(d).max():.1f} deg ({chain.links} links, {chain.anchors} anchors "
        f"along the track, {chain.anchored} frames anchored in their own run)"
    )
    return check, HeadingTurn(yaw_deg=yaw, chain=chain.as_dict())


def inspect_heading(ws: Any, *, max_pairs: int = 8, work_px: int = 640) -> dict[str, Any]:
    """Per sensor, the heading check for `inspect` (bounded: `max_pairs` pairs at `work_px`).

    Against the recorded attitude + gimbal where the frames have it, else against the GPS
    track's heading (what ``mosaic --assume-nadir`` uses).
    """
    frames = ws.frames
    out: dict[str, Any] = {}
    if not len(frames) or "lat_deg" not in frames:
        return out
    local = ws.local_frame()
    for sensor in sorted(set(frames["sensor"].astype(str))):
        fr = frames[frames["sensor"].astype(str) == sensor].sort_values("t_ns")
        fr = fr.reset_index(drop=True)
        refs = fr["file"].astype(str).to_numpy()
        cam = ws.cameras.get(sensor)
        if cam is None:  # the yaw does not need intrinsics; the principal point does
            try:
                img = load_image(ws, refs[0])
            except ValueError:
                continue
            cam = Camera.from_hfov(sensor, img.shape[1], img.shape[0], 60.0)
        fp = ws.frame_poses(fr, cam)
        against = "attitude"
        pose, ok = fp.pose, fp.ok
        if not ok.any():
            hd = heading_from_track(ws.telemetry, fr["t_ns"].to_numpy(np.int64), local)
            pose, why = poses_for_frames(
                fr,
                local,
                cam,
                ws.gimbal_frame,
                assume_nadir=True,
                heading_rad=hd,
                alt_m=ws.ellipsoidal_alt_m(fr),
            )
            ok, against = why == "", "track"
        R = np.asarray(pose.R_enu0_from_cam, np.float64)
        rows = np.flatnonzero(ok & (optical_depression_deg(R) >= NADIR_DEG))
        if len(rows) < 2:
            continue
        enu = np.asarray(pose.enu0_m, np.float64)[rows]
        check = measure_heading(
            _loader(ws, refs[rows]),
            enu,
            camera_yaw_deg(R[rows]),
            np.array([cam.cx, cam.cy]),
            against,
            short_side_m=short_side_m(cam, enu[:, 2]) if sensor in ws.cameras else None,
            max_pairs=max_pairs,
            work_px=work_px,
        )
        d = {**check.as_dict(), "message": check.message(sensor)}
        if against == "track":  # the mosaic's auto chains the images' yaw on enough anchors
            d["auto_takes_images"] = check.pairs >= CHAIN_AUTO_MIN_ANCHORS
        out[sensor] = d
    return out
