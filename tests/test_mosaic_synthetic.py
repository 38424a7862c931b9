# mypy: allow-untyped-defs
"""End-to-end mosaic tests on the simulator's survey with known truth (`uspi_batch.sim`).

The flight: the `survey` scenario (4 lines at 60 m AGL, nadir, 480x270 frames of a 70 deg
camera with plumb-bob distortion over a real aerial texture), recorded with independent
per-frame noise (GPS 1 m per horizontal axis and 1.5 m vertical, attitude 1 deg per angle)
and ingested like any flight. The truth is the simulator's true camera pose of every frame.
"""

from __future__ import annotations

import json
import math
import re
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest

from uspi_batch.geometry.camera import project_cam_points
from uspi_batch.geometry.geolocate import camera_pose, ray_plane, rays_enu0
from uspi_batch.mosaic import MosaicOptions, build_mosaic
from uspi_batch.mosaic.canvas import lonlat_to
from uspi_batch.sim import NoiseModel, ScenarioOptions
from uspi_batch.sim.flights import checkpoint_offsets, simulated_workspace, true_ground
from uspi_batch.workspace import FlightWorkspace

rasterio = pytest.importorskip("rasterio")

# One shared fixture (render 61 frames, two mosaics); the tests themselves are quick.
pytestmark = pytest.mark.slow

W_PX, H_PX = 480, 270
NOISE = NoiseModel(gps_sigma_h_m=1.0, gps_sigma_v_m=1.5, attitude_sigma_deg=1.0)


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    root = tmp_path_factory.mktemp("mosaic")
    fl = simulated_workspace(
        "survey",
        root,
        seed=1,
        noise=NOISE,
        options=ScenarioOptions(rgb_size=(W_PX, H_PX), thermal=False),
    )
    ws = FlightWorkspace.open(fl.flight)
    out = root / "m.tif"
    summary = build_mosaic(ws, out, MosaicOptions(blend="full"))
    tel_out = root / "tel.tif"
    tel_summary = build_mosaic(
        ws, tel_out, MosaicOptions(blend="average", refine=False, web_outputs=False)
    )
    return fl, ws, out, summary, tel_out, tel_summary


def _truth_patch(fl, ds, col: int, row: int, half: int) -> np.ndarray:
    """The true ground texture (BGR) on the mosaic's grid around (col, row)."""
    from pyproj import Transformer

    cc, rr = np.meshgrid(
        np.arange(col - half, col + half + 1), np.arange(row - half, row + half + 1)
    )
    x, y = ds.transform @ (cc.ravel() + 0.5, rr.ravel() + 0.5)
    tr = Transformer.from_crs(ds.crs.to_wkt(), "EPSG:4326", always_xy=True)
    lon, lat = tr.transform(np.asarray(x), np.asarray(y))
    enu = fl.local.enu_from_geodetic(lat, lon, np.full(len(lat), fl.local.alt0_m))
    rgb = true_ground(fl, enu[:, 0], enu[:, 1], float(ds.res[0]))
    return np.ascontiguousarray(rgb.reshape(*cc.shape, 3)[..., ::-1])


def _grid(spacing_m: float = 12.0) -> list[tuple[float, float]]:
    g = np.arange(-60.0, 60.0 + 1e-9, spacing_m)
    return [(float(e), float(n)) for e in g for n in g]


def _mosaic_offsets_m(
    fl, tif: Path, points_en: list[tuple[float, float]] | None = None
) -> np.ndarray:
    """Offset (m, east/north) of the mosaic's content from the true texture at ground points."""
    with rasterio.open(tif) as ds:
        img = ds.read([3, 2, 1]).transpose(1, 2, 0).copy()  # BGR for OpenCV
        alpha = ds.read(4)
        to = lonlat_to(ds.crs)
        out = []
        half, search = 18, 14
        for e, n in points_en if points_en is not None else _grid():
            lat, lon, _ = fl.local.geodetic_from_enu(np.array([[e, n, 0.0]]))
            x, y = to(lon, lat)
            col, row = ~ds.transform @ (float(x[0]), float(y[0]))
            c, r = math.floor(col), math.floor(row)
            w = half + search
            if c - w < 0 or r - w < 0 or c + w >= ds.width or r + w >= ds.height:
                continue
            if alpha[r - w : r + w + 1, c - w : c + w + 1].min() < 255:
                continue
            tmpl = _truth_patch(fl, ds, c, r, half)
            win = img[r - w : r + w + 1, c - w : c + w + 1]
            res = cv2.matchTemplate(win, tmpl, cv2.TM_CCOEFF_NORMED)
            _, best, _, loc = cv2.minMaxLoc(res)
            if best < 0.5:
                continue
            # Sub-pixel peak by a parabola through the neighbours.
            dx, dy = float(loc[0] - search), float(loc[1] - search)
            if 0 < loc[0] < res.shape[1] - 1:
                a, b_, cc = res[loc[1], loc[0] - 1], res[loc[1], loc[0]], res[loc[1], loc[0] + 1]
                dx += 0.5 * (a - cc) / (a - 2 * b_ + cc)
            if 0 < loc[1] < res.shape[0] - 1:
                a, b_, cc = res[loc[1] - 1, loc[0]], res[loc[1], loc[0]], res[loc[1] + 1, loc[0]]
                dy += 0.5 * (a - cc) / (a - 2 * b_ + cc)
            out.append([dx * ds.res[0], -dy * ds.res[1]])
        return np.asarray(out)


def test_refined_georegistration_beats_telemetry(flight):
    fl, ws, _, summary, _, _ = flight
    to = lonlat_to(summary["canvas"].crs)
    d_ref = checkpoint_offsets(fl, ws, summary["H_final"], to)
    d_tel = checkpoint_offsets(fl, ws, summary["H_telemetry"], to)
    rms_ref = float(np.sqrt((d_ref**2).sum(axis=1).mean()))
    rms_tel = float(np.sqrt((d_tel**2).sum(axis=1).mean()))
    print(
        f"\nsurvey checkpoints: telemetry-only RMS {rms_tel:.3f} m, refined RMS {rms_ref:.3f} m; median residual {summary['median_residual_px']:.3f} px"
    )
    assert rms_tel > 1.0  # the noise is really there
    assert rms_ref < 0.5
    assert rms_ref < 0.5 * rms_tel
    assert summary["median_residual_px"] < 2.0


def test_mosaic_content_matches_true_ground_texture(flight):
    fl, _, out, _, tel_out, _ = flight
    d = _mosaic_offsets_m(fl, out)
    d_tel = _mosaic_offsets_m(fl, tel_out)
    assert len(d) >= 20 and len(d_tel) >= 20
    rms = float(np.sqrt((d**2).sum(axis=1).mean()))
    rms_tel = float(np.sqrt((d_tel**2).sum(axis=1).mean()))
    print(
        f"\nmosaic vs true texture at {len(d)} checkpoints: refined RMS {rms:.3f} m, telemetry-only {rms_tel:.3f} m"
    )
    assert rms < 0.5
    assert rms < 0.5 * rms_tel


def test_geotiff_reads_back_with_crs_transform_alpha(flight):
    _, _, out, summary, _, _ = flight
    canvas = summary["canvas"]
    with rasterio.open(out) as ds:
        assert ds.crs.to_epsg() == 32618  # UTM 18N: the simulator's origin at 76.9 W
        assert ds.count == 4 and ds.dtypes[0] == "uint8"
        assert ds.colorinterp[3] == rasterio.enums.ColorInterp.alpha
        assert tuple(ds.transform)[:6] == pytest.approx(tuple(canvas.transform)[:6])
        assert (ds.width, ds.height) == (canvas.width, canvas.height)
        assert ds.block_shapes[0] == (512, 512)
        assert ds.overviews(1)
        assert ds.tags(ns="IMAGE_STRUCTURE").get("LAYOUT") == "COG"
        rgba = ds.read()
    alpha = rgba[3]
    assert set(np.unique(alpha)) <= {0, 255}
    assert 0.5 < (alpha == 255).mean() < 1.0
    assert not rgba[:3, alpha == 0].any()  # no colour where there is no data
    # Alpha covers exactly the union of the final footprints (up to the edge pixels).
    from shapely.geometry import Polygon
    from shapely.ops import unary_union

    from uspi_batch.mosaic.project import apply_h

    A = canvas.A_px_from_crs
    polys = [
        Polygon(
            apply_h(
                A @ H,
                np.array(
                    [[-0.5, -0.5], [W_PX - 0.5, -0.5], [W_PX - 0.5, H_PX - 0.5], [-0.5, H_PX - 0.5]]
                ),
            )
        )
        for i, H in summary["H_final"].items()
    ]
    union = unary_union(polys)
    mask = np.zeros_like(alpha)
    for g in getattr(union, "geoms", [union]):
        cv2.fillPoly(mask, [np.round(np.asarray(g.exterior.coords)).astype(np.int32)], 255)
    inner = cv2.erode(mask, np.ones((7, 7), np.uint8))
    outer = cv2.dilate(mask, np.ones((7, 7), np.uint8))
    assert (alpha[inner == 255] == 255).mean() > 0.995
    assert (alpha[outer == 0] == 0).all()


def test_cog_layout_validated_by_gdal(flight):
    _, _, out, _, _, _ = flight
    head = out.read_bytes()[:1000]
    # GDAL's COG driver writes its structural metadata ghost area first: IFDs before data.
    assert b"LAYOUT=IFDS_BEFORE_DATA" in head and b"BLOCK_ORDER=ROW_MAJOR" in head
    if shutil.which("gdalinfo") is None:
        pytest.skip("gdalinfo not installed")
    info = subprocess.run(["gdalinfo", str(out)], capture_output=True, text=True, check=True).stdout
    assert "LAYOUT=COG" in info
    assert "Overviews:" in info
    assert "ALPHA" in info and "UTM zone 18N" in info


def test_located_point_lands_on_its_target_in_the_mosaic(flight):
    """A point geolocated with the (noisy) telemetry lands within the telemetry error of its target."""
    fl, ws, out, _, _, _ = flight
    fr = ws.frames
    i = 15
    row = fr.iloc[i]
    cam = ws.cameras["rgb"]
    C, R = fl.true_pose("rgb", int(row.t_ns))
    P = np.array([[C[0] + 5.0, C[1] - 3.0, 0.0]])
    u, v = project_cam_points(cam, (P - C) @ R)
    pose = camera_pose(
        ws.local_frame(),
        cam,
        np.array([row.lat_deg]),
        np.array([row.lon_deg]),
        np.array([row.alt_m]),
        np.array([[row.qw, row.qx, row.qy, row.qz]]),
        np.array([[row.gimbal_qw, row.gimbal_qx, row.gimbal_qy, row.gimbal_qz]]),
        ws.gimbal_frame,
    )
    rays, _ = rays_enu0(cam, pose, u, v)
    est = ray_plane(ws.local_frame(), pose, rays, 0.0, 1.0)
    with rasterio.open(out) as ds:
        to = lonlat_to(ds.crs)
        xl, yl = to(est.lon_deg, est.lat_deg)
        lat, lon, _ = fl.local.geodetic_from_enu(P)
        xt, yt = to(lon, lat)
        located = np.array(~ds.transform @ (float(xl[0]), float(yl[0])))
        truth_px = np.array(~ds.transform @ (float(xt[0]), float(yt[0])))
        res_m = float(ds.res[0])
    # Where the target's texture actually is in the mosaic (template match around the truth).
    d = _mosaic_offsets_m(fl, out, [(float(P[0, 0]), float(P[0, 1]))])
    assert d.shape == (1, 2)
    target_px = truth_px + np.array([d[0, 0], -d[0, 1]]) / res_m
    err_m = float(np.linalg.norm(located - target_px)) * res_m
    # Telemetry error of one frame: 1 m GPS per axis and 1 deg at 60 m, both horizontal axes.
    tel_sigma_m = math.hypot(1.0, 60.0 * math.radians(1.0)) * math.sqrt(2)
    assert err_m < 3 * tel_sigma_m


def test_web_outputs_and_qa_table(flight):
    _, _, out, summary, _, _ = flight
    stem = out.with_suffix("")
    b = json.loads(Path(f"{stem}.bounds.json").read_text())
    with rasterio.open(out) as ds:
        from pyproj import Transformer

        tr = Transformer.from_crs(ds.crs.to_wkt(), "EPSG:4326", always_xy=True)
        west, bt, r, t = ds.bounds
        lon, lat = tr.transform([west, r, west, r], [bt, bt, t, t])
    # The Web Mercator box contains the mosaic's corners and is not much larger.
    assert b["south_deg"] <= min(lat) + 1e-9 and b["north_deg"] >= max(lat) - 1e-9
    assert b["west_deg"] <= min(lon) + 1e-9 and b["east_deg"] >= max(lon) - 1e-9
    assert (b["north_deg"] - b["south_deg"]) < 1.05 * (max(lat) - min(lat))
    png = cv2.imread(f"{stem}.png", cv2.IMREAD_UNCHANGED)
    assert (
        png is not None and png.shape[2] == 4 and png.shape[:2] == (b["height_px"], b["width_px"])
    )
    html = Path(f"{stem}.html").read_text()
    assert "imageOverlay" in html and "data:image/png;base64" in html
    _assert_offline(html)
    qa = pd.read_csv(f"{stem}.frames.csv", keep_default_na=False)
    assert len(qa) == summary["frames"] == len(FlightWorkspace.open(out.parent / "flight").frames)
    # time_s in full: the seconds and nanoseconds of t_ns, as the reports write them
    raw = pd.read_csv(f"{stem}.frames.csv", dtype={"time_s": str, "t_ns": "int64"})
    sec, frac = raw["time_s"].str.split(".", expand=True).T.to_numpy()
    assert (sec.astype(np.int64) * 1_000_000_000 + frac.astype(np.int64) == raw["t_ns"]).all()
    skipped = qa[qa["status"] == "skipped"]
    assert (skipped["reason"] != "").all()
    acc = qa[qa["status"] == "accepted"]
    assert len(acc) == summary["accepted"] >= 20
    # The sequential pass's models, or "adjusted" for a frame it did not refine but the
    # adjustment did; refinement_status is the final word and counts as the summary does.
    assert set(acc["refinement_model"]) - {""} <= {"similarity", "affine", "homography", "adjusted"}
    assert (acc["refinement_status"] == "refined").sum() == summary["refined"]
    adj = acc["adjustment"] == "adjusted"
    assert (acc.loc[adj, "refinement_status"] == "refined").all()
    assert (acc.loc[~adj, "refinement_status"] == acc.loc[~adj, "adjustment"]).all()
    assert (acc["sequential_status"] != "").all()
    assert (pd.to_numeric(acc["residual_px"], errors="coerce").dropna() < 3).mean() > 0.9


def test_cli_feather_with_targets(flight, tmp_path):
    _, ws, _, _, _, _ = flight
    rep = tmp_path / "targets.csv"
    pd.DataFrame(
        {
            "target_id": ["t1"],
            "label": ["car"],
            "method": ["ray_nominal"],
            "status": ["ok"],
            "lat_deg": [ws.frames.lat_deg[5]],
            "lon_deg": [ws.frames.lon_deg[5]],
        }
    ).to_csv(rep, index=False)
    out = tmp_path / "cli.tif"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "uspi_batch",
            "mosaic",
            str(ws.path),
            "--out",
            str(out),
            "--blend",
            "feather",
            "--targets",
            str(rep),
            "--json",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert s["accepted"] >= 20 and s["blend"] == "feather"
    html = Path(f"{out.with_suffix('')}.html").read_text()
    _assert_offline(html)
    # The marker is a GeoJSON point feature at the target with its id and label as properties.
    feats = [
        json.loads(m)
        for m in re.findall(r'(\{"features": \[\{.*?\}\], "type": "FeatureCollection"\})', html)
    ]
    pts = [f for fc in feats for f in fc["features"] if f["geometry"]["type"] == "Point"]
    assert (
        len(pts) == 1
        and pts[0]["properties"]["target"] == "t1"
        and pts[0]["properties"]["label"] == "car"
    )
    assert np.allclose(
        pts[0]["geometry"]["coordinates"], [ws.frames.lon_deg[5], ws.frames.lat_deg[5]]
    )


def _assert_offline(html: str) -> None:
    """The page loads nothing from the network: no http(s) script or stylesheet, Leaflet inline."""
    tags = re.findall(r"<(?:script|link)\b[^>]*>", html, flags=re.I)
    assert tags and not [
        t for t in tags if re.search(r"""(?:src|href)\s*=\s*["']?(?:https?:)?//""", t, flags=re.I)
    ], tags
    assert "L.map(" in html and "Leaflet" in html  # the library itself is in the page


def test_provenance_raster_names_a_frame_whose_final_footprint_holds_the_pixel(flight):
    """X.provenance.tif: aligned with the mosaic, uint32, 0 exactly where the mosaic is empty,
    and each pixel's frame (stored + 1) is an accepted frame whose final footprint (the QA
    table's WKT) contains the pixel."""
    import shapely
    from shapely.geometry import Point

    _, _, out, summary, _, _ = flight
    stem = out.with_suffix("")
    qa = pd.read_csv(f"{stem}.frames.csv", keep_default_na=False)
    acc = qa[qa["status"] == "accepted"]
    fps = {
        int(f) + 1: shapely.from_wkt(w)
        for f, w in zip(acc["frame"], acc["footprint_wkt"], strict=True)
    }
    assert len(fps) == summary["accepted"]
    with rasterio.open(out) as ds, rasterio.open(f"{stem}.provenance.tif") as pv:
        assert pv.count == 1 and pv.dtypes[0] == "uint32"
        assert (pv.width, pv.height) == (ds.width, ds.height)
        assert pv.transform == ds.transform and pv.crs == ds.crs
        assert pv.overviews(1)  # a COG with its overviews
        alpha, prov = ds.read(4), pv.read(1)
        T = ds.transform
    assert ((prov == 0) == (alpha == 0)).all()
    assert set(np.unique(prov)) - {0} <= set(fps)
    assert len(set(np.unique(prov)) - {0}) >= 0.8 * len(fps)  # most frames supply pixels
    rng = np.random.default_rng(0)
    rows, cols = np.nonzero(prov)
    pick = rng.choice(len(rows), 3000, replace=False)
    res = abs(T.a)
    outside = 0
    for r, c in zip(rows[pick], cols[pick], strict=True):
        x, y = T @ (c + 0.5, r + 0.5)
        if not fps[int(prov[r, c])].buffer(1.5 * res).contains(Point(x, y)):
            outside += 1
    assert outside == 0
