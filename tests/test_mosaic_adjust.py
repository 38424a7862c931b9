# mypy: allow-untyped-defs
"""The adjustment stage's safeguards (`uspi_batch.mosaic.adjust.adjust_frames`).

A block of 12 nadir frames at 50 m with exact matches between them, plus one frame whose
telemetry is far off (30 m, an attitude prior of 10 deg: a loose prior) and which the
matcher could tie to the block only by a few, or by wrong, matches. Whatever the matches
say, that frame must end where its telemetry put it, and it must not pull the others.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from uspi_batch.geometry.camera import Camera
from uspi_batch.mosaic.adjust import (
    ADJ_ADJUSTED,
    ADJ_PAIRS,
    ADJ_SHIFT,
    ADJ_UNLINKED,
    MIN_LINK_MATCHES,
    _rotvec_matrices,
    adjust_frames,
    footprint_check,
)
from uspi_batch.mosaic.options import MosaicOptions
from uspi_batch.mosaic.project import (
    ProjectedFrames,
    Projection,
    apply_h,
    homography_enu_from_px,
    prior_corner_sigma_m,
)
from uspi_batch.mosaic.refine import PairMatches, Registration

W, H_PX = 640, 480
CORNERS = np.array([[0.0, 0.0], [W - 1.0, 0.0], [W - 1.0, H_PX - 1.0], [0.0, H_PX - 1.0]])
R_DOWN = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])  # image x east, y south


def _block(seed: int = 0, outlier_m: float = 30.0):
    """True and telemetry poses of 3 x 4 frames plus the outlier frame (row 12), whose
    telemetry is `outlier_m` east of where it is."""
    rng = np.random.default_rng(seed)
    C = np.array([[e, n, 50.0] for n in (0.0, 25.0, 50.0) for e in (0.0, 20.0, 40.0, 60.0)])
    C = np.vstack([C, [30.0, 75.0, 50.0]])  # the 13th frame: north of the block, overlapping row 3
    R = _rotvec_matrices(rng.normal(0, np.radians(1.0), (len(C), 3))) @ R_DOWN
    C_tel = C + rng.normal(0, 1.0, C.shape) * [1.0, 1.0, 1.5]
    C_tel[12] = C[12] + [outlier_m, 0.0, 0.0]  # 30 m off: far beyond the GPS sigma
    R_tel = _rotvec_matrices(rng.normal(0, np.radians(1.0), (len(C), 3))) @ R
    return C, R, C_tel, R_tel


def _matches(cam, C, R, i, k, n, rng):
    """`n` exact matches between frames i and k (ground points seen by both)."""
    g = rng.uniform(-40, 110, (20000, 2))
    G = np.c_[g, np.zeros(len(g))]
    uv, ok = [], []
    for f in (i, k):
        X = (G - C[f]) @ R[f]
        u = np.c_[cam.fx * X[:, 0] / X[:, 2] + cam.cx, cam.fy * X[:, 1] / X[:, 2] + cam.cy]
        uv.append(u)
        ok.append(
            (X[:, 2] > 0) & (u[:, 0] > 0) & (u[:, 0] < W - 1) & (u[:, 1] > 0) & (u[:, 1] < H_PX - 1)
        )
    both = np.flatnonzero(ok[0] & ok[1])[:n]
    return PairMatches(i, k, uv[0][both], uv[1][both])


def _stage(C_tel, R_tel, pairs, opts):
    """The adjust stage's inputs for telemetry poses (ENU = CRS: the identity between them)."""
    cam = Camera.from_hfov("rgb", W, H_PX, 60.0)
    projs = {}
    for f in range(len(C_tel)):
        Hf = homography_enu_from_px(cam, C_tel[f], R_tel[f], 0.0)
        Hf = Hf / Hf[2, 2]
        projs[f] = Projection(Hf, Hf, CORNERS, apply_h(Hf, CORNERS), 0.08, False, "nominal")
    sig_pos = (opts.gps_sigma_m, opts.gps_sigma_m, opts.gps_sigma_v())
    prior = {
        f: prior_corner_sigma_m(
            cam, C_tel[f], R_tel[f], 0.0, CORNERS, sig_pos, np.radians(opts.attitude_sigma())
        )
        for f in projs
    }
    pose = SimpleNamespace(enu0_m=C_tel, R_enu0_from_cam=R_tel)
    projected = ProjectedFrames(pose, projs, np.zeros(len(C_tel), bool), prior)  # type: ignore[arg-type]
    flight = SimpleNamespace(cam=cam)
    reg = Registration({f: projs[f].H_crs_from_px for f in projs}, pairs)
    return adjust_frames(flight, projected, reg, opts), projs  # type: ignore[arg-type]


def _block_pairs(cam, C, R, rng):
    return [
        _matches(cam, C, R, i, k, 60, rng)
        for i in range(12)
        for k in range(i)
        if np.linalg.norm(C[i, :2] - C[k, :2]) < 30
    ]


@pytest.fixture
def opts():
    # A loose attitude prior (10 deg): 3 sigma of the footprint corners is ~45 m, so only
    # the link rule and the corner bound keep the outlier where telemetry put it.
    return MosaicOptions(attitude_sigma_deg=10.0, gps_sigma_m=1.0)


def test_a_frame_with_too_few_matches_stays_on_its_telemetry(opts):
    cam = Camera.from_hfov("rgb", W, H_PX, 60.0)
    C, R, C_tel, R_tel = _block()
    rng = np.random.default_rng(1)
    pairs = _block_pairs(cam, C, R, rng)
    few = _matches(cam, C, R, 12, 9, MIN_LINK_MATCHES - 5, rng)  # true, but too few
    assert 0 < len(few.xy_i) < MIN_LINK_MATCHES
    (H, stats, status), projs = _stage(C_tel, R_tel, [*pairs, few], opts)
    assert status[12] == ADJ_UNLINKED
    np.testing.assert_array_equal(H[12], projs[12].H_crs_from_px)
    assert all(status[f] == ADJ_ADJUSTED for f in range(12))

    # The block itself is adjusted: its frames end nearer the truth than their telemetry.
    def err(Hs, f):
        Ht = homography_enu_from_px(cam, C[f], R[f], 0.0)
        return np.linalg.norm(
            apply_h(Hs[f], CORNERS) - apply_h(Ht / Ht[2, 2], CORNERS), axis=1
        ).max()

    tel = {f: projs[f].H_crs_from_px for f in projs}
    assert np.mean([err(H, f) for f in range(12)]) < 0.5 * np.mean([err(tel, f) for f in range(12)])
    assert stats["unlinked"] == 1.0


def test_a_frame_pulled_beyond_its_prior_is_put_back_and_does_not_pull_the_block(opts):
    """Enough matches, but they put the frame 30 m from its telemetry: beyond both priors'
    reach (3 sigma each, tight priors), so the pair is not used and the frame says why; the
    block's result is the one without it."""
    cam = Camera.from_hfov("rgb", W, H_PX, 60.0)
    C, R, C_tel, R_tel = _block()
    rng = np.random.default_rng(1)
    pairs = _block_pairs(cam, C, R, rng)
    tight = MosaicOptions(attitude_sigma_deg=1.0, gps_sigma_m=1.0)
    link = _matches(cam, C, R, 12, 9, 40, rng)
    (H, stats, status), projs = _stage(C_tel, R_tel, [*pairs, link], tight)
    assert status[12] == ADJ_PAIRS and stats["pairs_against_priors"] == 1.0
    np.testing.assert_array_equal(H[12], projs[12].H_crs_from_px)
    (H_alone, _s, _st), _ = _stage(C_tel[:12], R_tel[:12], pairs, tight)
    for f in range(12):
        np.testing.assert_allclose(H[f], H_alone[f], rtol=1e-6, atol=1e-9)


def test_a_frame_its_matches_pull_a_little_beyond_its_bound_is_rejected_and_put_back():
    """11 m off with tight priors (1 deg, 1 m: 3 sigma of its corners 7.5 m, the pair's reach
    15.3 m): the pair is used, the solve pulls the frame beyond its bound, so it is put back
    on its telemetry and the block solved without it."""
    cam = Camera.from_hfov("rgb", W, H_PX, 60.0)
    C, R, C_tel, R_tel = _block(outlier_m=11.0)
    rng = np.random.default_rng(1)
    pairs = _block_pairs(cam, C, R, rng)
    tight = MosaicOptions(attitude_sigma_deg=1.0, gps_sigma_m=1.0)
    link = _matches(cam, C, R, 12, 9, 40, rng)
    (H, stats, status), projs = _stage(C_tel, R_tel, [*pairs, link], tight)
    assert stats["pairs_against_priors"] == 0.0
    assert status[12] == ADJ_SHIFT
    np.testing.assert_array_equal(H[12], projs[12].H_crs_from_px)
    (H_alone, _s, _st), _ = _stage(C_tel[:12], R_tel[:12], pairs, tight)
    for f in range(12):
        np.testing.assert_allclose(H[f], H_alone[f], rtol=1e-6, atol=1e-9)


def test_footprint_check_reasons():
    cam = Camera.from_hfov("rgb", W, H_PX, 60.0)
    H0 = homography_enu_from_px(cam, np.array([0.0, 0.0, 50.0]), R_DOWN, 0.0)
    assert footprint_check(H0, H0, CORNERS, 3.0) == ""
    shifted = np.array([[1.0, 0, 5.0], [0, 1.0, 0], [0, 0, 1.0]]) @ H0
    assert footprint_check(shifted, H0, CORNERS, 3.0) == ADJ_SHIFT
    assert footprint_check(shifted, H0, CORNERS, 6.0) == ""
    big = np.diag([1.6, 1.6, 1.0]) @ H0  # 2.56x the area, corners within a loose bound
    assert footprint_check(big, H0, CORNERS, 100.0) == "rejected_area_ratio"
    flipped = np.diag([1.0, 1.0, 1.0]) @ H0
    flipped[2] = [0.0, 0.01, -2.4]  # the horizon crosses the image: vertices on both sides
    assert footprint_check(flipped, H0, CORNERS, 1e9) == "rejected_shape"
