# mypy: allow-untyped-defs
"""The camera yaw of a GPS-only flight from the chain of its images (`heading.chain_headings`).

Frames are rendered from a textured ground (0.1 m per pixel, nadir, no noise) along a flight a
GPS track cannot explain: a leg flown crabbed 30 deg (the camera's up is 30 deg left of the
direction of travel), a hover turning the camera 180 deg on the spot in two 90 deg steps (the
track's heading is meaningless there), and a leg back, crabbed the same way. The chain must
give every frame its true yaw; the track's heading is off by 30 deg on the legs and by
anything during the hover.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

GSD_M = 0.1
W_PX, H_PX = 480, 360


def _ground(seed: int = 0):
    """A 4000 x 4000 px texture of blobs at several scales (ORB finds corners on it)."""
    rng = np.random.default_rng(seed)
    g = np.zeros((4000, 4000), np.float32)
    for k, sigma in ((400, 21.0), (4000, 5.0), (40000, 1.5)):
        pts = rng.integers(0, 4000, (k, 2))
        layer = np.zeros_like(g)
        layer[pts[:, 1], pts[:, 0]] = rng.uniform(-1, 1, k).astype(np.float32)
        g += cv2.GaussianBlur(layer, (0, 0), sigma) * sigma
    g = (g - g.min()) / (g.max() - g.min())
    return (g * 255).astype(np.uint8)


def _render(ground, east_m: float, north_m: float, yaw_deg: float):
    """The nadir frame at (east, north) whose image up points along azimuth `yaw_deg`:
    image right is azimuth yaw + 90 (docs/mosaic.md, heading conventions)."""
    u, v = np.meshgrid(np.arange(W_PX, dtype=np.float32), np.arange(H_PX, dtype=np.float32))
    du, dv = u - (W_PX - 1) / 2, v - (H_PX - 1) / 2
    a = math.radians(yaw_deg)
    e = east_m + GSD_M * (du * math.cos(a) - dv * math.sin(a))
    n = north_m + GSD_M * (-du * math.sin(a) - dv * math.cos(a))
    col = (2000 + e / GSD_M).astype(np.float32)
    row = (2000 - n / GSD_M).astype(np.float32)
    return cv2.remap(ground, col, row, cv2.INTER_LINEAR)


def _flight():
    """(east, north, yaw, track yaw) per frame: leg out, hover turn, leg back."""
    travel = 60.0
    out = [
        (8.0 * k * math.sin(math.radians(travel)), 8.0 * k * math.cos(math.radians(travel)))
        for k in range(6)
    ]
    e5, n5 = out[-1]
    back = [
        (
            e5 - 8.0 * k * math.sin(math.radians(travel)),
            n5 - 8.0 * k * math.cos(math.radians(travel)),
        )
        for k in range(1, 6)
    ]
    yaw = [travel - 30.0] * 6 + [travel - 30.0 + 90.0, travel - 30.0 + 180.0] + [travel + 150.0] * 5
    pos = [*out, (e5, n5), (e5, n5), *back]
    # What --assume-nadir would take: the direction of travel, held through the hover.
    track = [travel] * 8 + [travel + 180.0] * 5
    return np.array(pos), np.array(yaw), np.array(track)


def test_chain_gives_every_frame_its_yaw_through_a_crab_and_a_hover_turn():
    from uspi_batch.mosaic.heading import chain_headings, wrap_deg

    ground = _ground()
    pos, yaw, track = _flight()
    frames = [_render(ground, e, n, y) for (e, n), y in zip(pos, yaw, strict=True)]
    enu = np.c_[pos, np.full(len(pos), 60.0)]
    t_ns = np.arange(len(pos), dtype=np.int64) * 3_000_000_000
    chain = chain_headings(
        lambda k: frames[k], t_ns, enu, track, np.array([(W_PX - 1) / 2, (H_PX - 1) / 2])
    )
    err = wrap_deg(chain.yaw_deg - yaw)
    print(f"\nchain: {chain.as_dict()}, yaw errors (deg): {np.round(err, 2)}")
    assert chain.links == len(pos) - 1  # the 90 deg turns are linked too
    assert chain.components == 1 and chain.anchored == len(pos)
    assert np.abs(err).max() < 1.0
    # The track's heading was 30 deg off on the legs and up to 150 deg during the hover.
    off = np.abs(wrap_deg(track - yaw))
    assert off[:6] == pytest.approx(30.0) and off.max() == pytest.approx(150.0)


def test_chain_break_falls_back_to_the_track_plus_the_nearest_anchor():
    """Frame 3 is unreadable: two runs, each anchored by its own pairs; a lone frame with
    no link takes the track plus the nearest anchor's discrepancy (the leg's crab)."""
    from uspi_batch.mosaic.heading import chain_headings, wrap_deg

    ground = _ground()
    pos, yaw, track = _flight()
    pos, yaw, track = pos[:6], yaw[:6], track[:6]
    frames = [_render(ground, e, n, y) for (e, n), y in zip(pos, yaw, strict=True)]

    def load(k):
        if k == 3:
            raise ValueError("unreadable")
        return frames[k]

    enu = np.c_[pos, np.full(len(pos), 60.0)]
    t_ns = np.arange(len(pos), dtype=np.int64) * 3_000_000_000
    chain = chain_headings(load, t_ns, enu, track, np.array([(W_PX - 1) / 2, (H_PX - 1) / 2]))
    err = wrap_deg(chain.yaw_deg - yaw)
    assert chain.links == 3 and chain.components == 3  # 0-1-2, 3 alone, 4-5
    assert np.abs(err[[0, 1, 2, 4, 5]]).max() < 1.0
    # Frame 3: the track (60) plus the nearest anchor's discrepancy (-30).
    assert abs(err[3]) < 1.0


def test_no_anchor_says_nothing():
    from uspi_batch.mosaic.heading import chain_headings

    ground = _ground()
    # Hovering only: no baseline along the track, so no absolute yaw.
    frames = [_render(ground, 0.0, 0.0, y) for y in (0.0, 40.0, 80.0)]
    enu = np.zeros((3, 3))
    chain = chain_headings(
        lambda k: frames[k],
        np.arange(3, dtype=np.int64),
        enu,
        np.zeros(3),
        np.array([240.0, 180.0]),
    )
    assert chain.links == 2 and chain.anchors == 0
    assert np.isnan(chain.yaw_deg).all()
