# mypy: allow-untyped-defs
"""The mosaic on real imagery: three GPS-only sets from one ZR10 flight (EXIF times to 1 s).

fixtures/real/zr10_survey (16 nadir frames, 2560x1440), zr10_descent (27 frames: a leg over
canopy, a hover turn, a descent onto grass) and zr10_turns (27 frames: legs joined by turns),
both 1280x720. The workspace is built by the public
`uspi-batch ingest` (telemetry CSV with --columns + image folder); the camera is a
distortion-free model whose HFOV `build_mosaic` estimates from frame-to-frame motion against
the GPS track (`--estimate-hfov`; about 52 deg, 0.027 m/px at 70 m AGL).
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

REAL = Path(__file__).resolve().parents[1] / "fixtures" / "real"
ZR10 = REAL / "zr10_survey"
DESCENT = REAL / "zr10_descent"
TURNS = REAL / "zr10_turns"

pytestmark = [pytest.mark.real, pytest.mark.slow]


@pytest.fixture(scope="module")
def zr10(tmp_path_factory):
    return _ingest(tmp_path_factory.mktemp("zr10"), ZR10 / "images")


@pytest.fixture(scope="module")
def zr10_descent(tmp_path_factory):
    return _ingest(tmp_path_factory.mktemp("zr10d"), DESCENT / "images")


@pytest.fixture(scope="module")
def zr10_turns(tmp_path_factory):
    return _ingest(tmp_path_factory.mktemp("zr10t"), TURNS / "images")


def _ingest(root, images):
    if not (ZR10 / "gps_utc.csv").is_file() or not images.is_dir():
        pytest.skip("ZR10 data not present")
    flight = root / "flight"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "uspi_batch",
            "ingest",
            str(ZR10 / "gps_utc.csv"),
            "--images",
            str(images),
            "--columns",
            "time_s=utc,lat_deg=lat,lon_deg=lon,alt_amsl_m=alt_msl",
            "--hfov-deg",
            "53",
            "--out",
            str(flight),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    if r.returncode != 0:
        pytest.skip(f"ingest of the ZR10 folder is not available: {r.stderr.strip()[-300:]}")
    return flight


def test_zr10_inspect_heading_check_finds_the_frames_moving_along_the_track(zr10):
    from uspi_batch.mosaic import inspect_heading
    from uspi_batch.workspace import FlightWorkspace

    h = inspect_heading(FlightWorkspace.open(zr10))["rgb"]
    print(f"\nZR10 inspect heading check: {h}")  # measured -0.8 deg, spread 1.5, 7 of 8 pairs
    assert h["against"] == "track" and 5 <= h["pairs"] <= 8
    assert abs(h["discrepancy_deg"]) < 5.0 and not h["warning"]


def test_zr10_gps_only_mosaic_registers_under_three_pixels(zr10, tmp_path):
    s, qa = _check_gps_only_mosaic(zr10, tmp_path, 16, 10)
    # Heading against the GPS track (the nadir assumption): the frames move along the track
    # (measured -0.6 deg median over 14 anchors), so nothing is warned; the chain of the
    # images gives every frame its yaw (the track's is wrong at the turns: up to 57 deg).
    h = s["heading"]
    print(f"ZR10 heading check: {h}")
    assert h["against"] == "track" and h["pairs"] >= 5
    assert abs(h["discrepancy_deg"]) < 5.0 and not h["warning"] and abs(h["applied_deg"]) < 5.0
    assert h["chain"]["anchored"] >= 14 and h["chain"]["links"] >= 12
    # Poses from the images: every accepted frame placed by the reconstruction.
    assert s["poses"]["source"] == "sfm"
    assert (qa.loc[qa["status"] == "accepted", "poses"] == "sfm").all()


def test_zr10_descent_over_canopy_is_mostly_refined(zr10_descent, tmp_path):
    # The leg over tree canopy (5-20 ORB matches per pair: unlinked before poses came from
    # the images) and the descent onto grass, downscaled to 1280x720.
    _, qa = _check_gps_only_mosaic(zr10_descent, tmp_path, 27, 12)
    acc = qa[qa["status"] == "accepted"]
    assert (acc["poses"] == "sfm").sum() >= 0.6 * len(acc)


def test_zr10_turns_a_set_the_defaults_were_not_tuned_on(zr10_turns, tmp_path):
    # Legs joined by turns (the track's heading is wrong at each), 1280x720; added after the
    # defaults were set: 18/27 accepted, 18 from the images, 1.44 px, 17.4 m when added.
    _, qa = _check_gps_only_mosaic(zr10_turns, tmp_path, 27, 12)
    acc = qa[qa["status"] == "accepted"]
    assert (acc["poses"] == "sfm").sum() >= 0.6 * len(acc)


def _check_gps_only_mosaic(flight, tmp_path, n_frames: int, min_accepted: int):
    """The issue's targets with the defaults: accepted >= `min_accepted`, >= 60 % of them
    refined, median residual < 3 px, frames placed by telemetry within 20 m of it, the
    canvas within the reach of the footprints, the GPS positions inside the mosaic."""
    from uspi_batch.mosaic import MosaicOptions, build_mosaic
    from uspi_batch.workspace import FlightWorkspace

    ws = FlightWorkspace.open(flight)
    out = tmp_path / "zr10.tif"
    # GPS-only, with the defaults a new user would give: nadir assumed (heading from the
    # track, attitude prior 5 deg), the field of view estimated from the frames against the
    # track (replacing the ingest's --hfov-deg 53 camera; by hand on the straight legs 52-54).
    s = build_mosaic(
        ws, out, MosaicOptions(assume_nadir=True, estimate_hfov=True, web_outputs=True)
    )
    est = [w for w in s["warnings"] if "estimated horizontal field of view" in w]
    assert est
    hfov = float(est[0].split("view ")[1].split(" deg")[0])
    assert 45.0 < hfov < 70.0  # 52.3 on the 16 frames; from 2 pairs only on the descent
    print(
        f"\nZR10: {s['accepted']}/{s['frames']} frames, {s['refined']} refined, median residual "
        f"{s['median_residual_px']:.2f} px at {s['resolution_m']:.4f} m/px; poses {s['poses']}"
    )
    assert s["crs"] == "EPSG:32651"
    assert s["accepted"] >= min_accepted
    assert s["refined"] >= 0.6 * s["accepted"]
    assert s["median_residual_px"] < 3.0
    # The camera SfM refines (focal length and a barrel distortion): 50.7 deg and k1 -0.196 on
    # the 16 frames, 57.4 deg and -0.156 on the descent at half size (focal and k1 trade off
    # there; 54.2 deg, -0.180 on its full-size frames), 47.6 deg on the turns set (46-51 on
    # full-size windows of the flight).
    assert 45.0 < s["poses"]["hfov_deg"] < 62.0 and -0.3 < s["poses"]["k1"] < -0.1
    qa = pd.read_csv(f"{out.with_suffix('')}.frames.csv", keep_default_na=False)
    assert len(qa) == n_frames
    assert (qa.loc[qa["status"] == "skipped", "reason"] != "").all()
    acc = qa[qa["status"] == "accepted"]
    # The QA table says the same as the summary: refined = final mapping from the images.
    assert (acc["refinement_status"] == "refined").sum() == s["refined"]
    assert set(acc["adjustment"]) <= {
        "adjusted",
        "sfm",
        "telemetry_unlinked",
        "rejected_matches_against_prior",
        "rejected_corner_shift",
        "rejected_area_ratio",
        "rejected_shape",
    }
    # No accepted frame moved more than 20 m from its telemetry footprint (any corner; the
    # telemetry at the corrected clock, the camera yaw from the images' chain, the refined
    # camera), and none beyond the bound the QA table reports for it: frames posed from the
    # images are held to it like the others.
    from uspi_batch.mosaic.project import apply_h

    moved = {f: float(np.max(d)) for f, d in s["corner_shifts_m"].items()}
    print("moved from the telemetry footprint (m):", {f: round(m, 1) for f, m in moved.items()})
    assert set(moved) == set(acc["frame"])
    assert max(moved.values()) <= 20.0, moved
    bound = dict(zip(acc["frame"], pd.to_numeric(acc["shift_bound_m"]), strict=True))
    assert all(moved[f] <= bound[f] + 1e-6 for f in moved)
    shift = dict(zip(acc["frame"], pd.to_numeric(acc["corner_shift_m"]), strict=True))
    assert all(shift[f] <= moved[f] + 1e-9 for f in moved)  # the QA figure is the mean
    w, h = float(ws.frames["width_px"].iloc[0]) - 1, float(ws.frames["height_px"].iloc[0]) - 1
    corners = np.array([[0.0, 0.0], [w, 0.0], [w, h], [0.0, h]])
    tel = np.vstack([apply_h(s["H_telemetry"][f], corners) for f in s["H_final"]])
    import rasterio

    with rasterio.open(out) as ds:
        assert ds.crs.to_epsg() == 32651 and ds.count == 4 and ds.overviews(1)
        # The frames' GPS positions fall inside the mosaic (nadir camera).
        from uspi_batch.mosaic.canvas import lonlat_to

        to = lonlat_to(ds.crs)
        fr = ws.frames
        acc = qa.loc[qa["status"] == "accepted", "frame"].to_numpy()
        x, y = to(fr.loc[acc, "lon_deg"].to_numpy(), fr.loc[acc, "lat_deg"].to_numpy())
        # Every mosaic pixel within the reach of the flight's footprints: the canvas stays
        # inside the telemetry footprints' box widened by the 20 m a frame may move.
        b, reach = ds.bounds, 20.0
        assert b.left >= tel[:, 0].min() - reach and b.right <= tel[:, 0].max() + reach
        assert b.bottom >= tel[:, 1].min() - reach and b.top <= tel[:, 1].max() + reach
        alpha = ds.read(4)
        for xi, yi in zip(x, y, strict=True):
            c, r = ~ds.transform @ (xi, yi)
            assert alpha[int(r), int(c)] == 255
    return s, qa
