"""ROS 1 / ROS 2 bag reader: real bags against rosbags read directly, conventions by hand."""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest

from uspi_batch.errors import IngestError, UsageError
from uspi_batch.export.rosbag import write_rosbag1, write_rosbag2
from uspi_batch.export.synthetic import T0_NS, Flight, frames_at, sample_image
from uspi_batch.geometry.camera import Camera
from uspi_batch.geometry.rotations import matrix_from_quat, quat_from_zyx_deg, zyx_deg_from_matrix
from uspi_batch.ingest._edge import quat_ned_frd_from_enu_flu, unify_gimbal_frames
from uspi_batch.ingest.pipeline import IngestOptions, ingest
from uspi_batch.ingest.rosbag import header_stamp_ns, read_bag
from uspi_batch.media.frames import load_frame

REAL = Path(__file__).resolve().parents[1] / "fixtures" / "real"
FIX = Path(__file__).resolve().parents[1] / "fixtures" / "real"


def bgr(rgb: np.ndarray) -> np.ndarray:
    """The writers take RGB images (rgb8 messages); every frame the package loads is BGR."""
    return rgb[:, :, ::-1]


def real(rel: str) -> Path:
    p = REAL / rel
    if not p.exists():
        pytest.skip(f"{p} not available")
    return p


def direct(path: Path, topic: str, default_typestore: bool = False) -> list[tuple[int, int, Any]]:
    """(log time, header stamp, message) of one topic, read with rosbags alone."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    kw = {"default_typestore": get_typestore(Stores.ROS2_HUMBLE)} if default_typestore else {}
    out = []
    with AnyReader([path], **kw) as r:
        conns = [c for c in r.connections if c.topic == topic]
        for c, t, raw in r.messages(connections=conns):
            m: Any = r.deserialize(raw, c.msgtype)
            st = m.header.stamp
            out.append((t, st.sec * 10**9 + st.nanosec, m))
    return out


# ----------------------------------------------------------------------------- real bags
def test_tilt_laser_navsatfix_positions_equal_rosbags():
    bag = real("rosbag/tilt_laser.bag")
    data = read_bag(bag)
    ref = direct(bag, "/position_gps")
    pos = data.telemetry.dropna(subset=["lat_deg"])
    assert len(pos) == len(ref) == 356
    np.testing.assert_array_equal(pos["t_ns"].to_numpy(), [s for _t, s, _m in ref])
    np.testing.assert_array_equal(pos["lat_deg"].to_numpy(), [m.latitude for *_x, m in ref])
    np.testing.assert_array_equal(pos["lon_deg"].to_numpy(), [m.longitude for *_x, m in ref])
    np.testing.assert_array_equal(pos["alt_m"].to_numpy(), [m.altitude for *_x, m in ref])
    assert data.clock == "unix" and data.vertical_datum == "ellipsoid"
    # Zurich
    assert 47.3 < pos["lat_deg"].mean() < 47.4 and 8.5 < pos["lon_deg"].mean() < 8.6


def test_tilt_laser_imu_attitude_is_converted_from_enu_flu():
    bag = real("rosbag/tilt_laser.bag")
    data = read_bag(bag)
    ref = direct(bag, "/imu_data")
    att = data.telemetry.dropna(subset=["qw"])
    assert len(att) == len(ref)
    np.testing.assert_array_equal(att["t_ns"].to_numpy(), [s for _t, s, _m in ref])
    # Independent check by axes: body forward (FLU x = FRD x) and body right (-FLU y)
    # expressed in NED are the ENU vectors with east/north swapped and up negated.
    R_enu_flu = matrix_from_quat(
        np.array(
            [[m.orientation.w, m.orientation.x, m.orientation.y, m.orientation.z] for *_x, m in ref]
        )
    )
    swap = np.array([[0, 1, 0], [1, 0, 0], [0, 0, -1]])
    fwd_ned = swap @ R_enu_flu @ np.array([1.0, 0, 0])
    right_ned = swap @ R_enu_flu @ np.array([0, -1.0, 0])
    R = matrix_from_quat(att[["qw", "qx", "qy", "qz"]].to_numpy())
    np.testing.assert_allclose(R[:, :, 0], fwd_ned, atol=1e-12)
    np.testing.assert_allclose(R[:, :, 1], right_ned, atol=1e-12)


def test_rosbag2_without_definitions_reads_with_default_typestore_but_is_refused_without_position():
    bag = real("rosbag/rosbag2_test")
    data = read_bag(bag, require_position=False)
    ref = direct(bag, "/imu", default_typestore=True)
    att = data.telemetry.dropna(subset=["qw"])
    assert len(att) == len(ref) == 1565
    np.testing.assert_array_equal(att["t_ns"].to_numpy(), [s for _t, s, _m in ref])
    q = quat_ned_frd_from_enu_flu(
        np.array(
            [[m.orientation.w, m.orientation.x, m.orientation.y, m.orientation.z] for *_x, m in ref]
        )
    )
    np.testing.assert_allclose(
        np.abs(np.sum(att[["qw", "qx", "qy", "qz"]].to_numpy() * q, axis=1)), 1.0, atol=1e-12
    )
    with pytest.raises(IngestError, match=r"rosbag2_test': bag has no position topic"):
        read_bag(bag)


@pytest.mark.parametrize("rel", ["rosbag/mcap_talker", "rosbag/sqlite3_talker", "rosbag/cdr_test"])
def test_official_ros2_bags_without_telemetry_are_refused_naming_the_bag(rel, tmp_path):
    bag = REAL / rel if (REAL / rel).exists() else FIX / rel
    if not bag.exists():
        pytest.skip(f"{bag} not available")
    with pytest.raises(IngestError, match=f"{bag.name}': bag has no position topic"):
        ingest([bag], tmp_path / "ws", IngestOptions())
    assert not (tmp_path / "ws").exists()


# ----------------------------------------------------------------------------- bad input
def test_garbage_empty_and_non_bag_folder_are_input_errors(tmp_path):
    g = tmp_path / "junk.bag"
    g.write_bytes(np.random.default_rng(0).bytes(3000))
    e = tmp_path / "empty.mcap"
    e.write_bytes(b"")
    folder = tmp_path / "notabag"
    folder.mkdir()
    (folder / "readme.txt").write_text("hello")
    for p, pat in ((g, "junk.bag': not a readable ROS bag"), (e, "empty.mcap': empty file")):
        with pytest.raises(IngestError, match=pat):
            read_bag(p)
    with pytest.raises(IngestError, match="notabag': folder is not a ROS 2 bag"):
        ingest([folder], tmp_path / "ws", IngestOptions())
    # a bag folder without metadata.yaml whose storage file is garbage, and broken metadata
    nometa = tmp_path / "nometa"
    nometa.mkdir()
    (nometa / "x.mcap").write_bytes(np.random.default_rng(1).bytes(3000))
    with pytest.raises(IngestError, match="nometa': not a readable ROS bag"):
        read_bag(nometa)
    badmeta = tmp_path / "badmeta"
    badmeta.mkdir()
    (badmeta / "metadata.yaml").write_text("rosbag2_bagfile_information: [\n")
    with pytest.raises(IngestError, match="badmeta': not a readable ROS bag"):
        read_bag(badmeta)


# ----------------------------------------------------------------------------- conventions
def test_imu_orientation_conventions_by_hand():
    # identity in REP 103: level, nose east -> yaw 90 in NED
    r, p, y = zyx_deg_from_matrix(matrix_from_quat(quat_ned_frd_from_enu_flu([[1.0, 0, 0, 0]])))
    np.testing.assert_allclose([r[0], p[0], y[0]], [0, 0, 90], atol=1e-12)
    # ENU yaw +90 (counter-clockwise from east) is facing north -> yaw 0
    c, s = np.cos(np.pi / 4), np.sin(np.pi / 4)
    r, p, y = zyx_deg_from_matrix(matrix_from_quat(quat_ned_frd_from_enu_flu([[c, 0, 0, s]])))
    np.testing.assert_allclose([r[0], p[0], y[0] % 360], [0, 0, 0], atol=1e-12)
    # nose up 10 deg in FLU is a rotation of -10 deg about +y (left) -> pitch +10
    h = np.radians(-10) / 2
    r, p, y = zyx_deg_from_matrix(
        matrix_from_quat(quat_ned_frd_from_enu_flu([[np.cos(h), 0, np.sin(h), 0]]))
    )
    np.testing.assert_allclose([r[0], p[0], y[0]], [0, 10, 90], atol=1e-12)


def test_gimbal_rows_in_a_minority_frame_are_converted_with_the_heading():
    t_att = np.array([0, 10**9], dtype=np.int64)
    q_att = quat_from_zyx_deg([0.0, 0.0], [0.0, 0.0], [90.0, 90.0])  # heading east
    g = quat_from_zyx_deg([0.0, 0.0, 0.0], [-45.0, -45.0, -45.0], [10.0, 10.0, 100.0])
    frames = np.array(["vehicle", "vehicle", "earth"])
    q, fr, unconv = unify_gimbal_frames(
        np.array([0, 5 * 10**8, 10**9], dtype=np.int64), g, frames, t_att, q_att
    )
    assert fr == "vehicle" and unconv == 0
    _r, p, y = zyx_deg_from_matrix(matrix_from_quat(q))
    np.testing.assert_allclose(p, -45.0, atol=1e-9)
    np.testing.assert_allclose(y, 10.0, atol=1e-9)  # earth yaw 100 - heading 90


# ----------------------------------------------------------------------------- synthetic bags
@pytest.fixture(scope="module")
def flight_bags(tmp_path_factory):
    d = tmp_path_factory.mktemp("bags")
    f = Flight()
    tel1 = f.telemetry(6.0)
    tel2 = Flight(lat0_deg=47.40, radius_m=150.0).telemetry(6.0, system_id=2)
    fr = frames_at(T0_NS + np.arange(4) * 1_500_000_000 + 50_000_000)
    cam = Camera(
        "rgb",
        64,
        48,
        np.array([[60.0, 0, 31.5], [0, 60.0, 23.5], [0, 0, 1]]),
        np.array([0.1, -0.01, 0.001, 0.002, 0.0005]),
    )
    paths = {
        "ros1": write_rosbag1(d / "f.bag", tel1, fr, sample_image, {"rgb": cam}),
        "mcap": write_rosbag2(d / "f_mcap", tel1, fr, sample_image, {"rgb": cam}),
        "px4": write_rosbag2(
            d / "f_px4",
            f.telemetry(6.0, amsl=True),
            fr,
            None,
            None,
            fmt="sqlite3",
            style="px4",
            gimbal_frame="earth",
        ),
        "multi": write_rosbag2(d / "multi", pd.concat([tel1, tel2], ignore_index=True)),
    }
    return paths, tel1, tel2, fr, cam


def test_camera_info_and_referenced_images(flight_bags):
    paths, _tel, _tel2, fr, cam = flight_bags
    for key in ("ros1", "mcap"):
        data = read_bag(paths[key])
        c = data.cameras["rgb"]
        np.testing.assert_array_equal(c.K, cam.K)
        np.testing.assert_array_equal(c.dist, cam.dist)
        assert c.distortion_model == "plumb_bob" and (c.width_px, c.height_px) == (64, 48)
        np.testing.assert_array_equal(data.frames["t_ns"].to_numpy(), fr["t_ns"].to_numpy())
        assert data.frames["file"].str.contains("#/rgb/image_raw@").all()
        for i in (0, 3):
            np.testing.assert_array_equal(
                load_frame(data.frames["file"].iloc[i]), bgr(sample_image(i))
            )


def test_px4_bag_is_amsl_with_earth_gimbal_and_capture_events(flight_bags):
    paths, tel, _tel2, fr, _cam = flight_bags
    data = read_bag(paths["px4"])
    assert data.vertical_datum == "egm96" and data.gimbal_frame == "earth"
    pos = data.telemetry.dropna(subset=["lat_deg"])
    np.testing.assert_array_equal(pos["lat_deg"].to_numpy(), tel["lat_deg"].to_numpy())
    # alt is float32 in px4_msgs: 6e-5 m at 500 m
    np.testing.assert_allclose(
        pos["alt_amsl_m"].to_numpy(), tel["alt_m"].to_numpy() - 47.0, atol=6.1e-5
    )
    assert data.capture_events is not None
    np.testing.assert_array_equal(
        data.capture_events["t_ns"].to_numpy(), fr["t_ns"].to_numpy() // 1000 * 1000
    )


def test_namespaced_vehicles_get_one_system_id_each(flight_bags):
    paths, tel1, tel2, _fr, _cam = flight_bags
    data = read_bag(paths["multi"])
    assert sorted(data.telemetry["system_id"].unique()) == [1, 2]
    for sid, tel in ((1, tel1), (2, tel2)):
        pos = data.telemetry[(data.telemetry["system_id"] == sid)].dropna(subset=["lat_deg"])
        np.testing.assert_array_equal(pos["lat_deg"].to_numpy(), tel["lat_deg"].to_numpy())


def test_topics_toml_overrides_the_choice(flight_bags, tmp_path):
    paths, _tel1, tel2, _fr, _cam = flight_bags
    toml = tmp_path / "topics.toml"
    toml.write_text(
        '[vehicles.7]\nposition = "/uav2/mavros/global_position/global"\nattitude = "/uav2/mavros/imu/data"\n'
    )
    data = read_bag(paths["multi"], toml)
    assert list(data.telemetry["system_id"].unique()) == [7]
    pos = data.telemetry.dropna(subset=["lat_deg"])
    np.testing.assert_array_equal(pos["lat_deg"].to_numpy(), tel2["lat_deg"].to_numpy())
    assert data.telemetry["gimbal_qw"].isna().all()
    toml.write_text('[vehicles.1]\nposition = "/nope"\n')
    with pytest.raises(UsageError, match="topic '/nope' is not in the bag"):
        read_bag(paths["multi"], toml)
    toml.write_text('[vehicles.1]\nposition = "/uav1/mavros/imu/data"\n')
    with pytest.raises(UsageError, match="is a sensor_msgs/msg/Imu, not a position message"):
        read_bag(paths["multi"], toml)


@pytest.mark.parametrize("key", ["ros1", "mcap"])
def test_truncated_bag_is_read_as_far_as_it_goes(flight_bags, tmp_path, key):
    paths, tel, _tel2, _fr, _cam = flight_bags
    src = paths[key]
    if src.is_dir():
        dst = tmp_path / "cut"
        dst.mkdir()
        shutil.copy(src / "metadata.yaml", dst / "metadata.yaml")
        f = next(src.glob("*.mcap"))
        (dst / f.name).write_bytes(f.read_bytes()[: int(f.stat().st_size * 0.6)])
    else:
        dst = tmp_path / "cut.bag"
        dst.write_bytes(src.read_bytes()[: int(src.stat().st_size * 0.6)])
    data = read_bag(dst)
    assert data.lost_messages >= 1 and data.loss_reasons
    pos = data.telemetry.dropna(subset=["lat_deg"])
    assert 0 < len(pos) < len(tel)
    ref = tel.set_index("t_ns").loc[pos["t_ns"].to_numpy()]
    np.testing.assert_array_equal(pos["lat_deg"].to_numpy(), ref["lat_deg"].to_numpy())
    m = ingest([dst], tmp_path / "ws", IngestOptions())
    assert m["lost_messages"] == data.lost_messages
    with pytest.raises(IngestError, match="--strict"):
        ingest([dst], tmp_path / "ws2", IngestOptions(strict=True))
    assert not (tmp_path / "ws2").exists()


def test_header_stamp_from_raw_bytes_matches_deserialization(flight_bags):
    from rosbags.highlevel import AnyReader

    paths, *_ = flight_bags
    for key in ("ros1", "mcap"):
        with AnyReader([paths[key]]) as r:
            conns = [c for c in r.connections if c.msgtype.endswith("Image")]
            for c, _t, raw in r.messages(connections=conns):
                m: Any = r.deserialize(raw, c.msgtype)
                assert (
                    header_stamp_ns(raw, not r.is2)
                    == m.header.stamp.sec * 10**9 + m.header.stamp.nanosec
                )


def test_bulk_decoding_equals_rosbags_deserialization(flight_bags):
    """The numpy fast path reads the same values rosbags' deserializer does, ROS 1 and ROS 2."""
    from rosbags.highlevel import AnyReader

    from uspi_batch.ingest.rosbag import FAST, fast_decode, normalize_type

    paths, *_ = flight_bags
    bags = [paths["ros1"], paths["mcap"]]
    if (REAL / "rosbag" / "rosbag2_test").exists():
        bags.append(REAL / "rosbag" / "rosbag2_test")  # real PoseStamped and Imu
    if (REAL / "rosbag" / "tilt_laser.bag").exists():
        bags.append(REAL / "rosbag" / "tilt_laser.bag")  # real ROS 1 frame_id strings
    checked = set()
    from rosbags.typesys import Stores, get_typestore

    for bag in bags:
        with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as r:
            for conn in r.connections:
                typ = normalize_type(conn.msgtype)
                if typ not in FAST or not conn.msgcount:
                    continue
                raws = [bytes(raw) for _c, _t, raw in r.messages(connections=[conn])]
                dec = fast_decode(typ, raws, not r.is2)
                assert dec is not None
                stamp, values = dec
                msgs: list[Any] = [r.deserialize(x, conn.msgtype) for x in raws]
                np.testing.assert_array_equal(
                    stamp, [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in msgs]
                )
                if typ == NAVSAT_T:
                    ref = [[m.status.status, m.latitude, m.longitude, m.altitude] for m in msgs]
                elif typ == RANGE_T:
                    ref = [[m.field_of_view, m.min_range, m.max_range, m.range] for m in msgs]
                else:
                    o = [
                        m.orientation
                        if typ == IMU_T
                        else m.pose.orientation
                        if typ == POSE_T
                        else m.quaternion
                        for m in msgs
                    ]
                    ref = [[q.w, q.x, q.y, q.z] for q in o]
                    if typ == IMU_T:
                        ref = [
                            [*x, m.orientation_covariance[0]]
                            for x, m in zip(ref, msgs, strict=True)
                        ]
                np.testing.assert_array_equal(values, np.asarray(ref, dtype=np.float64))
                checked.add(typ)
    assert {NAVSAT_T, IMU_T, QUAT_T, RANGE_T} <= checked


NAVSAT_T, IMU_T, QUAT_T, RANGE_T, POSE_T = (
    "sensor_msgs/msg/NavSatFix",
    "sensor_msgs/msg/Imu",
    "geometry_msgs/msg/QuaternionStamped",
    "sensor_msgs/msg/Range",
    "geometry_msgs/msg/PoseStamped",
)


@pytest.mark.parametrize("typ", [NAVSAT_T, IMU_T, QUAT_T, RANGE_T, POSE_T])
@pytest.mark.parametrize("ros1", [True, False])
def test_fast_decode_refuses_a_frame_id_length_pointing_outside_the_message(typ, ros1):
    """A damaged frame_id length (found by the fuzzer: 152,637,935 in a 642-byte message) must
    make the fast path step aside (None: the caller deserializes and counts the loss), never
    index outside the buffer."""
    import struct

    from uspi_batch.ingest.rosbag import fast_decode

    head = b"\x00\x01\x00\x00" if not ros1 else struct.pack("<I", 7)  # CDR header / seq
    good = head + struct.pack("<IiI", 1, 2, 4)[4:] + struct.pack("<I", 4) + b"map\x00" + bytes(80)
    bad = bytearray(good)
    struct.pack_into("<I", bad, 12, 152_637_935)
    assert fast_decode(typ, [good, bytes(bad)], ros1) is None
    assert fast_decode(typ, [bytes(bad)], ros1) is None


def test_compressed_images_are_referenced_with_their_size(tmp_path):
    f = Flight()
    fr = frames_at(T0_NS + np.arange(3) * 1_000_000_000)
    bag = write_rosbag2(
        tmp_path / "c", f.telemetry(3.0), fr, lambda i: sample_image(i, 80, 60), image_format="png"
    )
    data = read_bag(bag)
    assert data.frames["sensor"].unique().tolist() == ["rgb"]
    assert (data.frames["width_px"] == 80).all() and (data.frames["height_px"] == 60).all()
    np.testing.assert_array_equal(
        load_frame(data.frames["file"].iloc[2]), bgr(sample_image(2, 80, 60))
    )  # png: lossless


def test_tilt_laser_workspace_agrees_with_rosbags(tmp_path):
    bag = real("rosbag/tilt_laser.bag")
    m = ingest([bag], tmp_path / "ws", IngestOptions())
    tel = pd.read_parquet(tmp_path / "ws" / "telemetry.parquet")
    gps = direct(bag, "/position_gps")
    imu = direct(bag, "/imu_data")
    pos = tel.dropna(subset=["lat_deg"])
    np.testing.assert_array_equal(pos["lat_deg"].to_numpy(), [x.latitude for *_a, x in gps])
    np.testing.assert_array_equal(pos["alt_m"].to_numpy(), [x.altitude for *_a, x in gps])
    stamps = [s for _t, s, _m in gps] + [s for _t, s, _m in imu]
    assert m["time_span_ns"] == [min(stamps), max(stamps)]
    assert m["vertical_datum"] == "ellipsoid" and m["origin"]["how"] == "first_sample"
    assert m["origin"]["lat_deg"] == gps[int(np.argmin([s for _t, s, _m in gps]))][2].latitude


def test_mavros_mount_orientation_is_mavlink_angles_as_is(tmp_path):
    """mavros publishes quaternion_from_rpy(MOUNT_ORIENTATION): pitch -90 stays pitch -90 (down)."""
    from rosbags.rosbag2 import Writer

    from uspi_batch.export.rosbag import _header, build
    from uspi_batch.media.px4_msgs import fallback_typestore

    ts = fallback_typestore()
    q = quat_from_zyx_deg(0.0, -90.0, 0.0)
    bag = tmp_path / "m"
    with Writer(bag, version=9) as w:
        c1 = w.add_connection(
            "/mavros/global_position/global", "sensor_msgs/msg/NavSatFix", typestore=ts
        )
        c2 = w.add_connection(
            "/mavros/mount_control/orientation", "geometry_msgs/msg/Quaternion", typestore=ts
        )
        for k in range(3):
            t = T0_NS + k * 100_000_000
            fix = build(
                ts,
                "sensor_msgs/msg/NavSatFix",
                header=_header(ts, t),
                latitude=47.0,
                longitude=8.0,
                altitude=500.0,
            )
            w.write(c1, t, ts.serialize_cdr(fix, "sensor_msgs/msg/NavSatFix"))
            quat = build(
                ts,
                "geometry_msgs/msg/Quaternion",
                w=float(q[0]),
                x=float(q[1]),
                y=float(q[2]),
                z=float(q[3]),
            )
            w.write(c2, t + 5, ts.serialize_cdr(quat, "geometry_msgs/msg/Quaternion"))
    data = read_bag(bag)
    g = data.telemetry.dropna(subset=["gimbal_qw"])
    assert len(g) == 3 and data.gimbal_frame == "vehicle"
    np.testing.assert_array_equal(
        g["t_ns"].to_numpy(), T0_NS + np.arange(3) * 100_000_000 + 5
    )  # receive time: no header
    R = matrix_from_quat(g[["gimbal_qw", "gimbal_qx", "gimbal_qy", "gimbal_qz"]].to_numpy())
    np.testing.assert_allclose(
        R[:, :, 0], [[0, 0, 1]] * 3, atol=1e-12
    )  # optical axis straight down (NED z)


def _open_paths() -> list[str]:
    fd = Path("/proc/self/fd")
    out = []
    for f in fd.iterdir():
        try:
            out.append(str(f.resolve()))
        except OSError:  # closed while listing
            continue
    return out


@pytest.mark.skipif(not Path("/proc/self/maps").exists(), reason="needs Linux /proc")
def test_reading_an_mcap_bag_through_its_memory_map_leaves_no_file_or_map_open(flight_bags):
    paths, *_ = flight_bags
    bag = next(paths["mcap"].glob("*.mcap"))
    data = read_bag(paths["mcap"])
    assert len(data.frames) == 4
    assert str(bag.resolve()) not in _open_paths()
    maps = Path("/proc/self/maps").read_text(encoding="utf-8")
    assert bag.name not in maps
