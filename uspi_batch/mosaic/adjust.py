"""Global least-squares adjustment of all accepted frames (beyond the paper).

The sequential pass anchors each frame on earlier keyframes, so the first frames' telemetry
errors are inherited by everything after them. Here all accepted frames are solved at once
from each frame's telemetry as a prior weighted by its own uncertainty and the pairwise
inlier matches of the sequential pass as constraints, so independent telemetry errors
average out over the block instead of propagating. Two models:

- `adjust_poses` (default, ``--adjust-model pose``): the unknowns are each frame's camera
  pose corrections (position in ENU metres, attitude as a rotation vector); the image maps
  to the ground plane through the corrected pose. Priors: the GPS sigma per axis and the
  attitude sigma, i.e. the telemetry's true error model. Matches: pixel reprojection
  between the two frames of a pair. A pose separates a tilt (which bends the footprint into
  a trapezoid) from a shift, so the pairs' perspective pins each frame's attitude error
  down and the block's remaining error is the GPS noise averaged over the frames.
- `adjust` (``--adjust-model homography``): a correction homography ``C_i`` on each frame's
  telemetry mapping (``H_i = C_i H_i^tel``, in CRS metres normalised about the mosaic's
  centre by ``scale_m``). Priors: the telemetry footprint corners, ``(C_i(x) - x) /
  sigma_i`` with ``sigma_i`` the GPS sigma and the attitude sigma times height,
  root-sum-square. It cannot tell a tilt from a shift, so attitude errors average only as
  shifts do; kept for cameras whose intrinsics or ground plane are too poor for the pose model.

Both solve with `scipy.optimize.least_squares` (trust-region reflective, analytic sparse
Jacobian, LSMR steps), plain least squares first and then a soft-L1 loss to take the last
outliers out (docs/mosaic.md: why, measured against the hand-written Levenberg-Marquardt loop
this replaced).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray
from scipy.optimize import least_squares
from shapely.geometry import Polygon

from uspi_batch.mosaic.frames import MosaicFlight
from uspi_batch.mosaic.options import MosaicOptions
from uspi_batch.mosaic.project import ProjectedFrames, apply_h, jacobian_h
from uspi_batch.mosaic.refine import PairMatches, Registration

F64 = NDArray[np.float64]
NP = 8  # parameters of a correction homography
#: Jacobians up to this many entries (16 MB dense) are solved by the exact trust-region method.
DENSE_MAX_ENTRIES = 2_000_000
_PARAM_POS = ((0, 0), (0, 1), (0, 2), (1, 0), (1, 1), (1, 2), (2, 0), (2, 1))  # p_j -> entry of C


def _apply(P: F64, x: F64) -> F64:
    """Correction homographies with parameters P (N, 8) applied to points x (N, 2)."""
    den = P[:, 6] * x[:, 0] + P[:, 7] * x[:, 1] + 1.0
    X = ((1 + P[:, 0]) * x[:, 0] + P[:, 1] * x[:, 1] + P[:, 2]) / den
    Y = (P[:, 3] * x[:, 0] + (1 + P[:, 4]) * x[:, 1] + P[:, 5]) / den
    return np.c_[X, Y]


def block_preconditioner(J0: sp.csr_matrix, block: int) -> sp.csr_matrix:
    """Block-Jacobi change of variables ``theta = B u`` from the Jacobian at the start.

    Per frame, the `block` x `block` diagonal block ``A_f`` of ``J0^T J0`` (plus a tiny ridge)
    is factored ``A_f = L L^T`` and ``B_f = L^-T``, so that ``B^T J0^T J0 B`` has identity
    blocks on its diagonal. A frame's position and attitude are strongly correlated (a shift
    looks much like a tilt times the height); undone per frame, LSMR needs 10-20x fewer
    iterations per trust-region step.
    """
    A = (J0.T @ J0).tocsr()
    n = J0.shape[1] // block
    blocks = np.empty((n, block, block))
    for f in range(n):
        Af = A[f * block : (f + 1) * block, f * block : (f + 1) * block].toarray()
        Af += np.eye(block) * (1e-9 * max(float(np.trace(Af)), 1.0))
        blocks[f] = np.linalg.inv(np.linalg.cholesky(Af)).T
    return sp.block_diag(list(blocks), format="csr")


#: The banded Cholesky preconditioner is used while its band holds at most this many entries.
BANDED_MAX_ENTRIES = 20_000_000


class BandedPreconditioner:
    """The exact change of variables ``theta = B u``, ``B = L^-T``, from ``J0^T J0 = L L^T``.

    ``J0^T J0`` of a flight is banded in time order: a frame is matched only against the
    keyframes of the ring buffer (``--keyframes``), so its unknowns couple only with the
    next few hundred, whatever the number of frames. Its banded Cholesky factor (LAPACK
    ``dpbtrf``; ``n x bandwidth`` numbers) makes ``J B`` orthonormal at the start, so each
    LSMR solve of a trust-region step takes a handful of iterations where the block-Jacobi
    one (`block_preconditioner`) takes thousands on a long survey: its chains of frames tie
    the block's low-frequency shape only through the weak GPS priors, and the condition
    number grows with the square of the chain's length (250 frames: minutes per solve).
    `B` and `B^T` are applied by banded triangular solves (``dtbtrs``), never formed.
    """

    def __init__(self, J0: sp.csr_matrix, kd: int) -> None:
        from scipy.linalg import lapack  # (part of scipy, loaded with the solver)

        A = (J0.T @ J0).tocsr()
        n = A.shape[0]
        ridge = 1e-9 * max(float(A.diagonal().max()), 1.0)
        ab = np.zeros((kd + 1, n))  # lower band storage: ab[i - j, j] = A[i, j]
        Ac = sp.tril(A).tocoo()
        ab[Ac.row - Ac.col, Ac.col] = Ac.data
        ab[0] += ridge
        cb, info = lapack.dpbtrf(ab, lower=1)
        if info != 0:
            raise np.linalg.LinAlgError(f"banded Cholesky failed (info {info})")
        self.cb, self.kd, self.n = cb, kd, n
        self._tbtrs = lapack.dtbtrs

    def _solve(self, v: F64, trans: str) -> F64:
        x, info = self._tbtrs(self.cb, np.asarray(v, np.float64), uplo="L", trans=trans)
        if info != 0:  # pragma: no cover - a singular factor: dpbtrf would have failed
            raise np.linalg.LinAlgError(f"banded triangular solve failed (info {info})")
        return np.asarray(x, np.float64).reshape(-1)

    def B(self, u: F64) -> F64:
        """``L^-T u``."""
        return self._solve(u, trans="T")

    def Bt(self, w: F64) -> F64:
        """``L^-1 w``."""
        return self._solve(w, trans="N")


def bandwidth(J0: sp.csr_matrix) -> int:
    """The lower bandwidth of ``J0^T J0``: the largest column distance within a row of `J0`."""
    J = J0.tocsr()
    lens = np.diff(J.indptr)
    rows = np.flatnonzero(lens)
    if not len(rows):
        return 0
    lo = np.minimum.reduceat(J.indices, J.indptr[rows])
    hi = np.maximum.reduceat(J.indices, J.indptr[rows])
    return int((hi - lo).max())


def solve(
    fun: Any, jac: Any, theta0: F64, robust_scale: float, block: int, max_nfev: int = 100
) -> tuple[F64, int]:
    """`scipy.optimize.least_squares` (trust region, sparse Jacobian through LSMR), twice.

    Plain least squares first (it converges in a few steps from telemetry, even when the
    matches start hundreds of sigmas apart), then a soft-L1 loss at `robust_scale` sigmas
    from there to take the last outliers out. Returns the solution and the number of
    function evaluations. `jac(theta)` is the analytic sparse Jacobian (CSR), `block` the
    number of unknowns per frame (`block_preconditioner`); the solver's ``lsmr`` never forms
    the normal equations, so thousands of frames stay cheap. Large blocks are solved in the
    variables of `BandedPreconditioner` (the exact factor of ``J^T J`` at the start), or of
    `block_preconditioner` where the band would be too wide to store.
    """
    J0 = jac(theta0)
    if J0.shape[0] * J0.shape[1] <= DENSE_MAX_ENTRIES:
        # Small blocks: the exact trust-region solver on the dense Jacobian (an SVD per step)
        # converges where LSMR crawls on the worst-conditioned ones (the ZR10 frames with a
        # nadir guess: 200 evaluations of 66 unknowns without reaching the optimum).
        def jac_d(theta: F64) -> F64:
            return np.asarray(jac(theta).toarray())

        common: dict[str, Any] = {"method": "trf", "tr_solver": "exact", "x_scale": 1.0}
        r1 = least_squares(fun, theta0, jac=jac_d, loss="linear", max_nfev=max_nfev, **common)
        r2 = least_squares(
            fun, r1.x, jac=jac_d, loss="soft_l1", f_scale=robust_scale, max_nfev=max_nfev, **common
        )
        return np.asarray(r2.x, np.float64), int(r1.nfev + r2.nfev)
    kd = bandwidth(J0)
    if J0.shape[1] * (kd + 1) <= BANDED_MAX_ENTRIES:
        return _solve_banded(fun, jac, J0, kd, robust_scale, max_nfev)
    B = block_preconditioner(J0, block)

    def fun_u(u: F64) -> F64:
        return fun(B @ u)

    def jac_u(u: F64) -> sp.csr_matrix:
        return (jac(B @ u) @ B).tocsr()

    # Measured on the simulator's oblique orbit (36 frames, 9,500 matches): LSMR's default
    # tolerance (1e-6) leaves each step inexact and the trust region crawls (100+ evaluations
    # without reaching the optimum); at 1e-8 with the block preconditioner it reaches the
    # exact optimum's cost to 1e-7 in about 30 evaluations.
    common = {
        "method": "trf",
        "tr_solver": "lsmr",
        "tr_options": {"atol": 1e-8, "btol": 1e-8},
        "x_scale": 1.0,
    }
    u0 = np.zeros(B.shape[1])
    r1 = least_squares(fun_u, u0, jac=jac_u, loss="linear", max_nfev=max_nfev, **common)
    r2 = least_squares(
        fun_u, r1.x, jac=jac_u, loss="soft_l1", f_scale=robust_scale, max_nfev=max_nfev, **common
    )
    return np.asarray(B @ r2.x, np.float64), int(r1.nfev + r2.nfev)


def _solve_banded(
    fun: Any, jac: Any, J0: sp.csr_matrix, kd: int, robust_scale: float, max_nfev: int
) -> tuple[F64, int]:
    """`solve` for large blocks, in the variables of `BandedPreconditioner` (``theta = B u``);
    the Jacobian ``J B`` is handed to LSMR as a linear operator (``B`` is dense: never formed)."""
    from scipy.sparse.linalg import LinearOperator, lsmr  # (scipy, loaded with the solver)

    pre = BandedPreconditioner(J0, kd)
    n = J0.shape[1]

    def fun_u(u: F64) -> F64:
        return fun(pre.B(u))

    def jac_u(u: F64) -> LinearOperator:
        J = jac(pre.B(u))
        return LinearOperator(
            J.shape,
            matvec=lambda v: J @ pre.B(np.ravel(v)),
            rmatvec=lambda w: pre.Bt(J.T @ np.ravel(w)),
            dtype=np.float64,
        )

    common: dict[str, Any] = {
        "method": "trf",
        "tr_solver": "lsmr",
        "tr_options": {"atol": 1e-8, "btol": 1e-8},
        "x_scale": 1.0,
    }
    # Start from the Gauss-Newton step at the telemetry (in these variables ``J0 B`` is
    # orthonormal, so LSMR takes a few iterations): the trust region then starts at the
    # step's length instead of 1, which it would double its way up from, one evaluation each.
    f0 = fun_u(np.zeros(n))
    u0 = lsmr(jac_u(np.zeros(n)), -f0, atol=1e-8, btol=1e-8)[0]
    if not float(np.sum(fun_u(u0) ** 2)) < float(np.sum(f0**2)):
        u0 = np.zeros(n)
    r1 = least_squares(fun_u, u0, jac=jac_u, loss="linear", max_nfev=max_nfev, **common)
    r2 = least_squares(
        fun_u, r1.x, jac=jac_u, loss="soft_l1", f_scale=robust_scale, max_nfev=max_nfev, **common
    )
    return pre.B(np.asarray(r2.x, np.float64)), int(r1.nfev + r2.nfev)


def _scale(P: F64) -> F64:
    """Linear scale (sqrt of the affine part's determinant) of corrections P (N, 8)."""
    return np.sqrt(np.abs((1 + P[:, 0]) * (1 + P[:, 4]) - P[:, 1] * P[:, 3]))


def _matrices(P: F64) -> F64:
    """(N, 3, 3) correction homographies from parameters (N, 8)."""
    M = np.empty((len(P), 3, 3))
    M[:, 0] = np.c_[1 + P[:, 0], P[:, 1], P[:, 2]]
    M[:, 1] = np.c_[P[:, 3], 1 + P[:, 4], P[:, 5]]
    M[:, 2] = np.c_[P[:, 6], P[:, 7], np.ones(len(P))]
    return M


def _apply_m(M: F64, x: F64) -> F64:
    """Per-point homographies M (N, 3, 3) applied to points x (N, 2)."""
    q = np.einsum("nij,nj->ni", M, np.c_[x, np.ones(len(x))])
    return q[:, :2] / q[:, 2:3]


def _matrix(p: F64) -> F64:
    return np.array([[1 + p[0], p[1], p[2]], [p[3], 1 + p[4], p[5]], [p[6], p[7], 1.0]])


def adjust(
    frames: list[int],
    H_tel: dict[int, F64],
    corners_px: dict[int, F64],
    sigma_prior_m: dict[int, float],
    pairs: list[PairMatches],
    sigma_match_m: float,
    scale_m: float = 100.0,
) -> tuple[dict[int, F64], dict[str, float]]:
    """Adjusted homographies (undistorted px -> CRS metres) for `frames`, and statistics."""
    idx = {f: n for n, f in enumerate(frames)}
    pairs = [p for p in pairs if p.i in idx and p.k in idx and len(p.xy_i)]
    all_c = np.vstack([apply_h(H_tel[f], corners_px[f]) for f in frames])
    o = all_c.mean(axis=0)
    S = np.array(
        [[1 / scale_m, 0, -o[0] / scale_m], [0, 1 / scale_m, -o[1] / scale_m], [0, 0, 1.0]]
    )
    Sinv = np.linalg.inv(S)
    # Prior points: each frame's footprint corners, normalised.
    pr_x, pr_f, pr_w = [], [], []
    for f in frames:
        c = apply_h(S @ H_tel[f], corners_px[f])
        pr_x.append(c)
        pr_f.append(np.full(len(c), idx[f]))
        pr_w.append(np.full(len(c), scale_m / sigma_prior_m[f]))
    px = np.vstack(pr_x)
    pf = np.concatenate(pr_f)
    pw = np.concatenate(pr_w)
    if pairs:
        ma = np.vstack([apply_h(S @ H_tel[p.i], p.xy_i) for p in pairs])
        mb = np.vstack([apply_h(S @ H_tel[p.k], p.xy_k) for p in pairs])
        mi = np.concatenate([np.full(len(p.xy_i), idx[p.i]) for p in pairs])
        mk = np.concatenate([np.full(len(p.xy_i), idx[p.k]) for p in pairs])
    else:
        ma = mb = np.zeros((0, 2))
        mi = mk = np.zeros(0, np.intp)
    wm = scale_m / sigma_match_m
    n = len(frames)

    def fun(theta: F64) -> F64:
        P = theta.reshape(n, NP)
        r_prior = (_apply(P[pf], px) - px) * pw[:, None]
        # Residuals are measured in each frame's own (telemetry-mapped) coordinates: a match
        # of i and k maps b through C_k and back through C_i^-1 (and the other way round).
        # Ground-space differences would reward a collective shrink of the block, whose
        # match cost falls linearly with scale while the priors' cost rises quadratically.
        M = _matrices(P)
        Minv = np.linalg.inv(M)
        r1 = ma - _apply_m(Minv[mi] @ M[mk], mb)
        r2 = mb - _apply_m(Minv[mk] @ M[mi], ma)
        r_match = np.c_[r1, r2] * (wm / np.sqrt(2.0))
        return np.concatenate([r_prior.ravel(), r_match.ravel()])

    nr_prior = 2 * len(px)
    nrows = nr_prior + 4 * len(ma)
    wmm = wm / np.sqrt(2.0)
    ones_a = np.c_[ma, np.ones(len(ma))]
    ones_b = np.c_[mb, np.ones(len(mb))]
    m_idx = np.arange(len(ma))

    def jac(theta: F64) -> sp.csr_matrix:
        """Analytic Jacobian (sparse): priors depend on their frame, matches on both frames."""
        P = theta.reshape(n, NP)
        rows, cols, vals = [], [], []
        # Priors: d C(x) / d p for the correction homography C.
        Pp = P[pf]
        x, y = px[:, 0], px[:, 1]
        d = Pp[:, 6] * x + Pp[:, 7] * y + 1.0
        nX = (1 + Pp[:, 0]) * x + Pp[:, 1] * y + Pp[:, 2]
        nY = Pp[:, 3] * x + (1 + Pp[:, 4]) * y + Pp[:, 5]
        k = np.arange(len(px))
        zero = np.zeros_like(x)
        dX = [x / d, y / d, 1 / d, zero, zero, zero, -nX * x / d**2, -nX * y / d**2]
        dY = [zero, zero, zero, x / d, y / d, 1 / d, -nY * x / d**2, -nY * y / d**2]
        for j in range(NP):
            rows += [2 * k, 2 * k + 1]
            cols += [pf * NP + j, pf * NP + j]
            vals += [dX[j] * pw, dY[j] * pw]
        if len(ma):
            M = _matrices(P)
            Minv = np.linalg.inv(M)
            # r1 = a - pi(Minv_i M_k b), r2 = b - pi(Minv_k M_i a); pi(z) = z[:2] / z[2].
            for off, f_in, f_out, src in ((0, mi, mk, ones_b), (2, mk, mi, ones_a)):
                Mi = Minv[f_in]
                z = np.einsum("nij,nj->ni", Mi @ M[f_out], src)
                for j, (rj, cj) in enumerate(_PARAM_POS):
                    # d z / d p_j of the outer frame: Minv_in E_j src; of the inner: -Minv_in E_j z.
                    for f, dz in (
                        (f_out, Mi[:, :, rj] * src[:, cj : cj + 1]),
                        (f_in, -Mi[:, :, rj] * z[:, cj : cj + 1]),
                    ):
                        dpi = (dz[:, :2] * z[:, 2:3] - z[:, :2] * dz[:, 2:3]) / z[:, 2:3] ** 2
                        for c in range(2):
                            rows.append(nr_prior + 4 * m_idx + off + c)
                            cols.append(f * NP + j)
                            vals.append(-dpi[:, c] * wmm)
        return sp.csr_matrix(
            (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
            shape=(nrows, n * NP),
        )

    theta0 = np.zeros(n * NP)
    r0 = fun(theta0)
    # Plain least squares first (Gauss-Newton converges in a few steps from telemetry, even
    # when the matches start hundreds of sigmas apart), then the robust loss from there
    # to take the last outliers out.
    theta, nfev = solve(fun, jac, theta0, robust_scale=3.0, block=NP)
    sol_fun = fun(theta)
    out: dict[int, F64] = {}
    for f in frames:
        C = _matrix(theta[idx[f] * NP : (idx[f] + 1) * NP])
        H = Sinv @ C @ S @ H_tel[f]
        out[f] = H / H[2, 2]
    rm0 = r0[nr_prior:].reshape(-1, 4)[:, :2] / wm * np.sqrt(2.0) * scale_m
    rm1 = sol_fun[nr_prior:].reshape(-1, 4)[:, :2] / wm * np.sqrt(2.0) * scale_m
    stats = {
        "matches": float(len(ma)),
        "pairs": float(len(pairs)),
        "median_match_residual_before_m": float(np.median(np.linalg.norm(rm0, axis=1)))
        if len(ma)
        else float("nan"),
        "median_match_residual_after_m": float(np.median(np.linalg.norm(rm1, axis=1)))
        if len(ma)
        else float("nan"),
        "function_evaluations": float(nfev),
    }
    return out, stats


# --------------------------------------------------------------------------- pose adjustment


def _rotvec_matrices(w: F64) -> F64:
    """Rotation matrices (N, 3, 3) of rotation vectors w (N, 3) (Rodrigues)."""
    th = np.linalg.norm(w, axis=1)
    small = th < 1e-12
    k = w / np.where(small, 1.0, th)[:, None]
    Kx = np.zeros((len(w), 3, 3))
    Kx[:, 0, 1], Kx[:, 0, 2], Kx[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    Kx[:, 1, 0], Kx[:, 2, 0], Kx[:, 2, 1] = k[:, 2], -k[:, 1], k[:, 0]
    s, c = np.sin(th)[:, None, None], (1.0 - np.cos(th))[:, None, None]
    return np.eye(3)[None] + s * Kx + c * (Kx @ Kx)


def _plane_homographies(K_inv: F64, C: F64, R: F64, up_m: F64) -> F64:
    """(N, 3, 3) undistorted px -> (E, N) on the planes U = up_m (`project.homography_enu_from_px`)."""
    M = R @ K_inv
    h = (up_m - C[:, 2])[:, None]
    H = np.stack(
        [C[:, 0:1] * M[:, 2] + h * M[:, 0], C[:, 1:2] * M[:, 2] + h * M[:, 1], M[:, 2]], axis=1
    )
    return H


class _PoseProblem:
    """The pose adjustment's residuals and sparse Jacobian (see `adjust_poses`).

    The unknowns are scaled by their prior sigmas (``theta = P / sigma``, P = 3 position
    corrections in m and 3 attitude corrections in rad per frame), so the prior residuals are
    ``theta`` itself and every unknown is of order one for the trust region.
    """

    def __init__(
        self,
        frames: list[int],
        K: F64,
        C_enu_m: dict[int, F64],
        R_enu_from_cam: dict[int, F64],
        up_m: dict[int, float],
        sigma_pos_m: tuple[float, float, float] | F64,
        sigma_att_rad: float | F64,
        pairs: list[PairMatches],
        sigma_match_px: float,
    ) -> None:
        self.idx = idx = {f: n for n, f in enumerate(frames)}
        self.pairs = pairs = [p for p in pairs if p.i in idx and p.k in idx and len(p.xy_i)]
        self.n = len(frames)
        self.K_inv: F64 = np.linalg.inv(K).astype(np.float64)
        self.C0 = np.stack([np.asarray(C_enu_m[f], np.float64) for f in frames])
        self.R0 = np.stack([np.asarray(R_enu_from_cam[f], np.float64) for f in frames])
        U = np.array([up_m[f] for f in frames], np.float64)
        self.o = np.r_[self.C0[:, :2].mean(axis=0), 0.0]  # work about the block's centre
        self.C0c = self.C0 - self.o
        self.Uc = U - self.o[2]
        counts = [len(p.xy_i) for p in pairs]
        if pairs:
            self.pa = np.c_[np.vstack([p.xy_i for p in pairs]), np.ones(sum(counts))]
            self.pb = np.c_[np.vstack([p.xy_k for p in pairs]), np.ones(sum(counts))]
            self.pm = np.repeat(np.arange(len(pairs)), counts)
        else:
            self.pa = self.pb = np.zeros((0, 3))
            self.pm = np.zeros(0, np.intp)
        self.qi = np.array([idx[p.i] for p in pairs], np.intp)
        self.qk = np.array([idx[p.k] for p in pairs], np.intp)
        # Per frame (n, 6): frames posed by structure from motion have tighter attitude priors.
        self.sig = np.c_[
            np.broadcast_to(np.asarray(sigma_pos_m, np.float64), (self.n, 3)),
            np.broadcast_to(np.asarray(sigma_att_rad, np.float64).reshape(-1, 1), (self.n, 3)),
        ]
        self.wm = 1.0 / (sigma_match_px * np.sqrt(2.0))
        self.sigma_match_px = sigma_match_px
        # The Jacobian's sparsity, fixed, as CSR arrays built once: the 6n prior rows (identity),
        # then 4 residuals per match, each with the 6 unknowns of both frames of its pair in
        # column order (the lower frame first). Each `jac` only fills the values in: building
        # it through COO (index arrays, conversion, sort, stack) cost 6x the values' memory.
        m = len(self.pa)
        blk = np.arange(6)
        lo = np.minimum(self.qi, self.qk)[self.pm]
        hi = np.maximum(self.qi, self.qk)[self.pm]
        self._swap = (self.qi > self.qk)[self.pm]  # frame k's unknowns come first in the row
        cols = np.concatenate([6 * lo[:, None] + blk, 6 * hi[:, None] + blk], axis=1)  # (m, 12)
        nnz = 6 * self.n + 48 * m
        itype = np.int32 if nnz < 2**31 - 1 else np.int64
        self._indices = np.r_[np.arange(6 * self.n), np.repeat(cols, 4, axis=0).ravel()]
        self._indices = self._indices.astype(itype)
        self._indptr = np.r_[np.arange(6 * self.n + 1), 6 * self.n + 12 * np.arange(1, 4 * m + 1)]
        self._indptr = self._indptr.astype(itype)

    def P(self, theta: F64) -> F64:
        """Corrections (n, 6) in metres and radians from the scaled unknowns."""
        return theta.reshape(self.n, 6) * self.sig

    def homs(self, P: F64) -> F64:
        R = _rotvec_matrices(P[:, 3:]) @ self.R0
        return _plane_homographies(self.K_inv, self.C0c + P[:, :3], R, self.Uc)

    def fun(self, theta: F64) -> F64:
        H = self.homs(self.P(theta))
        if not len(self.pa):
            return theta.copy()
        Hinv = np.linalg.inv(H)
        # Pixel reprojection both ways: b into frame i, a into frame k (one G per pair).
        z1 = np.einsum("nij,nj->ni", (Hinv[self.qi] @ H[self.qk])[self.pm], self.pb)
        z2 = np.einsum("nij,nj->ni", (Hinv[self.qk] @ H[self.qi])[self.pm], self.pa)
        r1 = self.pa[:, :2] - z1[:, :2] / z1[:, 2:3]
        r2 = self.pb[:, :2] - z2[:, :2] / z2[:, 2:3]
        return np.concatenate([theta, (np.c_[r1, r2] * self.wm).ravel()])

    def jac(self, theta: F64) -> sp.csr_matrix:
        """Sparse Jacobian: identity for the priors, two 4x6 blocks per match.

        Chain rule through the 3x3 homographies (their derivatives by central differences):
        a residual of pair (i, k) depends on ``G = H_in^-1 H_out``, ``dG/dp_out = H_in^-1 dH_out``
        and ``dG/dp_in = -H_in^-1 dH_in G``; the projection ``pi(z) = z[:2] / z[2]`` gives
        ``dpi = (dz[:2] z[2] - z[:2] dz[2]) / z[2]^2``.
        """
        n, nr = self.n, 6 * self.n
        eye = sp.identity(nr, format="csr")
        if not len(self.pa):
            return eye
        P = self.P(theta)
        H = self.homs(P)
        Hinv = np.linalg.inv(H)
        h_step = np.r_[np.full(3, 1e-4), np.full(3, 1e-6)]  # m, rad
        dH = np.empty((6, n, 3, 3))
        for j in range(6):
            e = np.zeros((n, 6))
            e[:, j] = h_step[j]
            # Derivative per scaled unknown: d/dtheta = sigma d/dP.
            dH[j] = (self.homs(P + e) - self.homs(P - e)) * (self.sig[:, j] / (2 * h_step[j]))[
                :, None, None
            ]
        J = {"i": np.empty((len(self.pa), 4, 6)), "k": np.empty((len(self.pa), 4, 6))}
        pm = self.pm
        for off, f_in, f_out, src, names in (
            (0, self.qi, self.qk, self.pb, ("k", "i")),
            (2, self.qk, self.qi, self.pa, ("i", "k")),
        ):
            Hi_inv = Hinv[f_in]
            G = Hi_inv @ H[f_out]
            z = np.einsum("nij,nj->ni", G[pm], src)
            # All six parameters at once: dG (6, pairs, 3, 3) -> dz (6, M, 3).
            for name, dG in zip(
                names,
                (Hi_inv[None] @ dH[:, f_out], -(Hi_inv[None] @ dH[:, f_in] @ G[None])),
                strict=True,
            ):
                dz = np.matmul(dG[:, pm], src[None, :, :, None])[..., 0]
                zw = z[None, :, 2:3]
                dpi = (dz[..., :2] * zw - z[None, :, :2] * dz[..., 2:3]) / zw**2
                J[name][:, off : off + 2, :] = -dpi.transpose(1, 2, 0) * self.wm
        s = self._swap[:, None, None]
        vals = np.concatenate(
            [np.where(s, J["k"], J["i"]), np.where(s, J["i"], J["k"])], axis=2
        )  # (m, 4, 12) in the row's column order
        data = np.r_[np.ones(nr), vals.ravel()]
        return sp.csr_matrix(
            (data, self._indices, self._indptr), shape=(nr + 4 * len(self.pa), nr), copy=False
        )

    def median_residual_px(self, r: F64) -> float:
        if not len(self.pa):
            return float("nan")
        d = np.linalg.norm(r[6 * self.n :].reshape(-1, 4)[:, :2], axis=1)
        return float(np.median(d) / self.wm)


def adjust_poses(
    frames: list[int],
    K: F64,
    C_enu_m: dict[int, F64],
    R_enu_from_cam: dict[int, F64],
    up_m: dict[int, float],
    H_crs_from_enu: dict[int, F64],
    sigma_pos_m: tuple[float, float, float] | F64,
    sigma_att_rad: float | F64,
    pairs: list[PairMatches],
    sigma_match_px: float,
) -> tuple[dict[int, F64], dict[str, float], dict[int, tuple[F64, F64]]]:
    """Adjusted homographies (undistorted px -> CRS metres) from corrected camera poses.

    Returns the homographies, statistics and the adjusted poses ``(C_enu_m, R_enu_from_cam)``.

    Each frame's unknowns are a position correction ``dC`` (ENU metres) and an attitude
    correction ``dw`` (rotation vector in ENU, radians: ``R = exp([dw]x) R_tel``); its image
    maps to the ground plane through the pose (`project.homography_enu_from_px`) and then to
    the CRS through ``H_crs_from_enu`` (the telemetry DLT's ENU -> CRS part, constant over
    the small corrections). Priors: ``dC / sigma_pos_m`` (east, north, up) and
    ``dw / sigma_att_rad`` per frame (one value for all, or per frame: (n, 3) and (n,)), the telemetry's own independent errors, so the
    priors alone fix the gauge. Matches: the reprojection of each matched feature into the
    other frame of its pair, in *pixels* / ``sigma_match_px`` (scale-free: a ground-space
    residual would reward shrinking the block). A pose, unlike an 8-parameter homography,
    separates a tilt (keystone) from a shift, so the pairs' perspective tells the
    attitude errors apart from the GPS errors, and the block's error falls to the GPS
    noise averaged over the frames. Plain least squares first, then soft-L1 (3 sigma).
    """
    pb = _PoseProblem(
        frames, K, C_enu_m, R_enu_from_cam, up_m, sigma_pos_m, sigma_att_rad, pairs, sigma_match_px
    )
    theta0 = np.zeros(6 * pb.n)
    r0 = pb.fun(theta0)
    theta, nfev = solve(pb.fun, pb.jac, theta0, robust_scale=3.0, block=6)
    r1 = pb.fun(theta)
    P = pb.P(theta)
    H = pb.homs(P)
    T = np.array([[1.0, 0.0, pb.o[0]], [0.0, 1.0, pb.o[1]], [0.0, 0.0, 1.0]])  # centred -> ENU
    out: dict[int, F64] = {}
    for f in frames:
        G = H_crs_from_enu[f] @ T @ H[pb.idx[f]]
        out[f] = G / G[2, 2]
    n = pb.n
    stats = {
        "matches": float(len(pb.pa)),
        "pairs": float(len(pb.pairs)),
        "median_match_residual_before_px": pb.median_residual_px(r0),
        "median_match_residual_after_px": pb.median_residual_px(r1),
        "rms_position_correction_m": float(np.sqrt(np.mean(np.sum(P[:, :3] ** 2, axis=1))))
        if n
        else 0.0,
        "rms_attitude_correction_deg": float(
            np.degrees(np.sqrt(np.mean(np.sum(P[:, 3:] ** 2, axis=1))))
        )
        if n
        else 0.0,
        "function_evaluations": float(nfev),
    }
    Rw = _rotvec_matrices(P[:, 3:]) @ pb.R0
    poses = {f: (pb.C0[pb.idx[f]] + P[pb.idx[f], :3], Rw[pb.idx[f]]) for f in frames}
    return out, stats, poses


# ------------------------------------------------------------- the stage and its safeguards

#: Adjustment outcomes written to the QA table's ``adjustment`` column.
ADJ_ADJUSTED = "adjusted"
ADJ_SEQUENTIAL = "sequential"  # no adjustment run: the sequential pass's mapping
ADJ_UNLINKED = "telemetry_unlinked"  # no verified matches tie the frame to the block
ADJ_SHIFT = "rejected_corner_shift"
ADJ_AREA = "rejected_area_ratio"
ADJ_SHAPE = "rejected_shape"
#: Its matches put it (or its partner) beyond both priors' reach: the pairs are not used.
ADJ_PAIRS = "rejected_matches_against_prior"
#: Not tied to the block by verified matches, but posed from the images (structure from
#: motion, `mosaic.sfm`): its final mapping is its SfM pose.
ADJ_SFM = "sfm"

#: A frame takes part in the adjustment only with at least this many verified matches.
MIN_LINK_MATCHES = 15
#: Final footprint area over the telemetry footprint's outside this range is degenerate.
AREA_RATIO_RANGE = (0.5, 2.0)


def footprint_check(
    H: F64, H_tel: F64, fp_px: F64, bound_m: float, local_area: bool = False
) -> str:
    """Why the mapping `H` of a frame is not acceptable (``""`` when it is).

    The footprint under `H` must be a simple convex polygon in front of the camera (every
    vertex on the same side of the homography's line at infinity), its area within
    `AREA_RATIO_RANGE` of the telemetry footprint's, and no vertex more than `bound_m` from
    its telemetry position. With `local_area` (oblique or clipped frames) the area ratio is
    the local one at the footprint's centre (the ratio of the two mappings' Jacobian
    determinants there): a clipped oblique footprint's area is dominated by its far edge,
    which a 1 deg tilt moves by tens of metres (the simulator's orbit: ratio 0.499 for a
    frame whose corners stayed well inside their 3-sigma bound), while its centre's scale
    changes only as much as a degenerate fit would.
    """
    q = np.c_[fp_px, np.ones(len(fp_px))] @ H.T
    if not (np.all(q[:, 2] > 0) or np.all(q[:, 2] < 0)):
        return ADJ_SHAPE
    xy, xy_tel = q[:, :2] / q[:, 2:3], apply_h(H_tel, fp_px)
    shift = float(np.max(np.linalg.norm(xy - xy_tel, axis=1)))
    if not np.isfinite(shift) or shift > bound_m:
        return ADJ_SHIFT
    c = xy.mean(axis=0)
    poly, poly_tel = Polygon(xy - c), Polygon(xy_tel - c)
    if not poly.is_valid or poly.convex_hull.area > poly.area * (1 + 1e-6) + 1e-9:
        return ADJ_SHAPE
    if local_area:
        centre = np.asarray(Polygon(fp_px).centroid.coords[0], np.float64)
        det = abs(float(np.linalg.det(jacobian_h(H, centre))))
        ratio = det / max(abs(float(np.linalg.det(jacobian_h(H_tel, centre)))), 1e-300)
    else:
        ratio = poly.area / max(poly_tel.area, 1e-12)
    if not AREA_RATIO_RANGE[0] <= ratio <= AREA_RATIO_RANGE[1]:
        return ADJ_AREA
    return ""


def _beyond_telemetry(
    i: int, H: F64, flight: MosaicFlight, projected: ProjectedFrames, opts: MosaicOptions
) -> str:
    """`ADJ_SHIFT` when a corner of row i under `H` is beyond its telemetry bound (a frame
    whose prior is an SfM pose is held to its telemetry footprint too), else ``""``."""
    fp = projected.projs[i].footprint_px
    shift = projected.corner_shifts_m(i, H, fp)
    return (
        ""
        if float(shift.max()) <= projected.shift_bound_m(i, opts.max_corner_shift_m)
        else ADJ_SHIFT
    )


def _pair_agrees_with_priors(p: PairMatches, projected: ProjectedFrames) -> bool:
    """A pair's matches, mapped by both frames' priors, must land within the two priors'
    reach of each other (median gap at most 3 sigma of each prior, summed): a false pair
    (repetitive canopy, a field of grass matched one frame off) would otherwise drag a
    weakly tied block far from both priors, since its matches outweigh the priors."""
    projs = projected.projs
    gap = np.linalg.norm(
        apply_h(projs[p.i].H_crs_from_px, p.xy_i) - apply_h(projs[p.k].H_crs_from_px, p.xy_k),
        axis=1,
    )
    reach = 3.0 * (projected.prior_sigma_m.get(p.i, 0.0) + projected.prior_sigma_m.get(p.k, 0.0))
    return bool(len(gap)) and float(np.median(gap)) <= reach


def linked_frames(frames: list[int], pairs: list[PairMatches]) -> set[int]:
    """Frames tied to another frame by at least `MIN_LINK_MATCHES` verified matches."""
    count: dict[int, int] = dict.fromkeys(frames, 0)
    for p in pairs:
        if p.i in count and p.k in count:
            count[p.i] += len(p.xy_i)
            count[p.k] += len(p.xy_i)
    return {f for f, c in count.items() if c >= MIN_LINK_MATCHES}


def _solve_block(
    free: list[int],
    flight: MosaicFlight,
    projected: ProjectedFrames,
    pairs: list[PairMatches],
    opts: MosaicOptions,
) -> tuple[dict[int, F64], dict[str, float]]:
    """One adjustment of the `free` rows (the model of ``--adjust-model``)."""
    projs, pose, cam = projected.projs, projected.pose, flight.cam
    if opts.adjust_model == "pose":
        # Each frame's own telemetry errors as priors: GPS per axis (vertical 1.5x unless
        # given) and attitude; matches in pixels at the detection scale.
        det_scale = min(1.0, opts.feature_px / max(cam.width_px, cam.height_px))
        att = np.array(
            [
                math.radians(
                    projected.sfm_attitude_sigma_deg
                    if i in projected.sfm_rows
                    else opts.attitude_sigma()
                )
                for i in free
            ]
        )
        H, stats, _poses = adjust_poses(
            free,
            cam.K,
            {i: pose.enu0_m[i] for i in free},
            {i: pose.R_enu0_from_cam[i] for i in free},
            {i: projs[i].up_m for i in free},
            {i: projs[i].H_crs_from_px @ np.linalg.inv(projs[i].H_enu_from_px) for i in free},
            (opts.gps_sigma_m, opts.gps_sigma_m, opts.gps_sigma_v()),
            att,
            pairs,
            sigma_match_px=1.0 / det_scale,
        )
        return H, stats
    # Homography corrections with corner priors: GPS plus attitude times height.
    sig = {
        i: math.hypot(
            opts.gps_sigma_m,
            max(float(pose.enu0_m[i, 2]), 1.0) * math.radians(opts.attitude_sigma()),
        )
        for i in free
    }
    gsd_med = float(np.median([projs[i].gsd_m for i in free]))
    return adjust(
        free,
        {i: projs[i].H_crs_from_px for i in free},
        {i: projs[i].footprint_px for i in free},
        sig,
        pairs,
        sigma_match_m=gsd_med,
    )


def adjust_frames(
    flight: MosaicFlight, projected: ProjectedFrames, reg: Registration, opts: MosaicOptions
) -> tuple[dict[int, F64], dict[str, float], dict[int, str]]:
    """Stage *adjust*: the global least-squares adjustment of every accepted frame at once.

    Takes the projected frames (telemetry poses and mappings), the registration (sequential
    mappings and pairwise matches) and the options; returns the final mapping of every
    accepted row (undistorted px -> CRS m), the adjustment's statistics and each row's
    outcome (``adjusted``, ``sequential``, ``telemetry_unlinked``, ``rejected_*``).

    Safeguards: only rows linked by verified matches (`linked_frames`) are free; the others
    keep their telemetry mapping. After a solve, a row whose footprint fails
    `footprint_check` (area ratio to its prior outside 0.5..2, not convex) or has a corner
    beyond its telemetry bound (`ProjectedFrames.shift_bound_m`: ``max(3 sigma of the
    telemetry prior, --max-corner-shift-m)`` from the telemetry footprint, also for a frame
    whose prior is an SfM pose) is put back on its prior and the block is
    solved again without it, so a frame the matches could not hold cannot pull the others.
    """
    projs = projected.projs
    accepted = sorted(projs)
    if not (opts.refine and opts.adjust and reg.pairs):
        status = dict.fromkeys(accepted, ADJ_SEQUENTIAL)
        return dict(reg.H_seq), {}, status
    H_final = {i: projs[i].H_crs_from_px for i in accepted}
    verified = [p for p in reg.pairs if _pair_agrees_with_priors(p, projected)]
    # Linked only by matches that contradict the priors: said so, not "unlinked".
    against = linked_frames(accepted, reg.pairs) - linked_frames(accepted, verified)
    status = {
        i: ADJ_SFM if i in projected.sfm_rows else ADJ_PAIRS if i in against else ADJ_UNLINKED
        for i in accepted
    }
    free = accepted
    stats: dict[str, float] = {}
    for _round in range(5):
        pairs = [p for p in verified if p.i in free and p.k in free]
        free = sorted(linked_frames(free, pairs))
        pairs = [p for p in pairs if p.i in free and p.k in free]
        if not free or not pairs:
            break
        H, stats = _solve_block(free, flight, projected, pairs, opts)
        why = {
            i: footprint_check(
                H[i],
                projs[i].H_crs_from_px,
                projs[i].footprint_px,
                # Within its prior's reach (an SfM pose's own, tighter), and (below) within
                # its telemetry bound, also for a frame whose prior is an SfM pose.
                projected.prior_bound_m(i, opts.max_corner_shift_m),
                local_area=bool(projected.oblique[i] or projs[i].clipped),
            )
            or _beyond_telemetry(i, H[i], flight, projected, opts)
            for i in free
        }
        bad = {i: w for i, w in why.items() if w}
        status.update(bad)  # these stay on their telemetry mapping
        if not bad or _round == 4:
            good = [i for i in free if i not in bad]
            H_final.update({i: H[i] for i in good})
            status.update(dict.fromkeys(good, ADJ_ADJUSTED))
            break
        # Solve again without the frames put back on telemetry: they must not pull the rest.
        free = [i for i in free if i not in bad]
    stats["pairs_against_priors"] = float(len(reg.pairs) - len(verified))
    stats["rejected"] = float(sum(s.startswith("rejected") for s in status.values()))
    stats["unlinked"] = float(sum(s == ADJ_UNLINKED for s in status.values()))
    return H_final, stats, status
