"""Message decoding: header stamps and image sizes from raw bytes, telemetry values per message.

Three levels, cheapest first:

- `header_stamp_ns` / `image_size`: a few fields read straight from the serialized bytes
  (images are referenced, never decoded);
- `fast_decode`: many messages of one standard type at once with numpy (NavSatFix, Imu,
  QuaternionStamped, PoseStamped, Range), no per-message objects;
- `message_values`: one deserialized message (any selected type) -> its values in the units
  of the canonical tables, or None when the message carries no usable sample.
"""

from __future__ import annotations

import io
import struct
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from PIL import Image

from uspi_batch.ingest.rosbag.topics import (
    CAMINFO,
    CIMAGE,
    IMAGE,
    IMU,
    NAVSAT,
    POSE,
    PX4_ATT,
    PX4_CAPTURE,
    PX4_DIST,
    PX4_GIMBAL,
    PX4_GPOS,
    PX4_GPS,
    QUAT,
    QUAT_PLAIN,
    RANGE,
)

I64 = NDArray[np.int64]
F64 = NDArray[np.float64]

#: types whose messages start with a std_msgs/Header (stamp read from the raw bytes)
STAMPED = frozenset({NAVSAT, IMU, POSE, QUAT, RANGE, IMAGE, CIMAGE, CAMINFO})
#: types decoded in bulk straight from their serialized bytes (see `fast_decode`)
FAST = frozenset({NAVSAT, IMU, QUAT, POSE, RANGE})


# ----------------------------------------------------------------------------- raw headers
def header_stamp_ns(raw: bytes | memoryview, ros1: bool) -> int:
    """Header stamp (ns) straight from serialized bytes, without deserializing the message.

    ROS 1: ``uint32 seq, uint32 sec, uint32 nsec``; CDR: 4-byte encapsulation header, then
    ``int32 sec, uint32 nanosec`` (endianness from the encapsulation's second byte).
    """
    if ros1:
        sec, nsec = struct.unpack_from("<II", raw, 4)
    else:
        fmt = "<iI" if raw[1] == 1 else ">iI"
        sec, nsec = struct.unpack_from(fmt, raw, 4)
    return int(sec) * 1_000_000_000 + int(nsec)


def image_size(raw: bytes | memoryview, ros1: bool) -> tuple[int, int]:
    """(width, height) of a serialized sensor_msgs/Image, from its first fields."""
    if ros1:
        (n,) = struct.unpack_from("<I", raw, 12)
        h, w = struct.unpack_from("<II", raw, 16 + n)
    else:
        e = "<" if raw[1] == 1 else ">"
        (n,) = struct.unpack_from(e + "I", raw, 12)
        off = 16 + n
        off += (-(off - 4)) % 4  # CDR alignment is relative to the end of the 4-byte header
        h, w = struct.unpack_from(e + "II", raw, off)
    return int(w), int(h)


def compressed_size(msg: Any) -> tuple[int, int]:
    """(width, height) of a CompressedImage from its JPEG/PNG header (not decoded)."""
    with Image.open(io.BytesIO(bytes(msg.data))) as im:
        return int(im.size[0]), int(im.size[1])


def stamp_or_log(stamp_ns: int, log_ns: int) -> int:
    """The header stamp, or the receive time when the stamp is zero (unset)."""
    return stamp_ns if stamp_ns > 0 else log_ns


# ----------------------------------------------------------------------------- bulk decoding
def _gather(buf: NDArray[np.uint8], offs: I64, dtype: str) -> NDArray[Any]:
    size = np.dtype(dtype).itemsize
    idx = offs[:, None] + np.arange(size)
    return buf[idx].copy().view(dtype).ravel()


@dataclass
class _Packed:
    """Messages of one topic laid end to end, with each one's header stamp and body offset."""

    buf: NDArray[np.uint8]
    starts: I64  # where each message begins in `buf`
    lens: I64
    stamp_ns: I64
    body: I64  # offset of the first field after the header, relative to each start
    cdr: bool  # CDR aligns each primitive to its size (relative to raw offset 4)

    def align(self, off: I64, n: int) -> I64:
        return off + ((-(off - 4)) % n) if self.cdr else off

    def f8(self, off: I64, k: int = 0) -> F64:
        return _gather(self.buf, self.starts + off + 8 * k, "<f8")


def _pack(raws: list[bytes], ros1: bool) -> _Packed | None:
    """Header fields of every message; None when one does not fit the little-endian layout.

    Header: ROS 2 ``int32 sec, uint32 nanosec, string frame_id`` after the 4-byte
    encapsulation (string length with its NUL); ROS 1 ``uint32 seq, uint32 sec, uint32 nsec,
    string frame_id`` (no NUL, no padding).
    """
    lens = np.fromiter((len(r) for r in raws), dtype=np.int64, count=len(raws))
    starts = np.concatenate([[0], np.cumsum(lens)[:-1]]).astype(np.int64)
    buf = np.frombuffer(b"".join(raws), dtype=np.uint8)
    if lens.min() < 16 or (not ros1 and np.any(buf[starts + 1] != 1)):
        return None  # short data, or big-endian CDR
    sec = _gather(buf, starts + 4, "<u4" if ros1 else "<i4").astype(np.int64)
    nsec = _gather(buf, starts + 8, "<u4").astype(np.int64)
    frame_id_len = _gather(buf, starts + 12, "<u4").astype(np.int64)
    stamp = sec * 1_000_000_000 + nsec
    return _Packed(buf, starts, lens, stamp, 16 + frame_id_len, cdr=not ros1)


def fast_decode(typ: str, raws: list[bytes], ros1: bool) -> tuple[I64, F64] | None:
    """Decode many messages of one standard type at once (numpy, no per-message objects).

    Returns the header stamps (int64 ns, bit-exact) and a float64 value row per message:
    NavSatFix ``status, lat, lon, alt``; Imu ``w, x, y, z, orientation_covariance[0]``;
    QuaternionStamped / PoseStamped ``w, x, y, z``; Range ``fov, min, max, range``. None when a
    message does not fit the layout (big-endian CDR, short data): the caller deserializes.
    """
    if not raws or typ not in FAST:
        return None
    pk = _pack(raws, ros1)
    if pk is None:
        return None
    p = pk.body
    # Where each message's values end, checked before anything is read: a damaged frame_id
    # length would otherwise point the gathers far outside the buffer.
    if typ == NAVSAT:
        q = pk.align(pk.align(p + 1, 2) + 2, 8)  # status.service (uint16), then float64s
        need = q + 24
    elif typ == RANGE:
        q = pk.align(p + 1, 4)  # radiation_type (uint8), then float32s
        need = q + 16
    else:  # IMU, QUAT, POSE: a quaternion (x, y, z, w) after the header (PoseStamped: a point)
        q = pk.align(p, 8) + (24 if typ == POSE else 0)
        need = q + (40 if typ == IMU else 32)
    if np.any(need > pk.lens):
        return None
    cols: list[F64]
    if typ == NAVSAT:
        status = _gather(pk.buf, pk.starts + p, "i1").astype(np.float64)
        cols = [status, *(pk.f8(q, k) for k in range(3))]
    elif typ == RANGE:
        cols = [_gather(pk.buf, pk.starts + q + 4 * k, "<f4").astype(np.float64) for k in range(4)]
    else:
        x, y, z, w = (pk.f8(q, k) for k in range(4))
        cols = [w, x, y, z, *([pk.f8(q, 4)] if typ == IMU else [])]
    return pk.stamp_ns, np.column_stack(cols)


# ----------------------------------------------------------------------------- per message
def _navsat(m: Any) -> tuple[float, ...] | None:
    return None if m.status.status < 0 else (m.latitude, m.longitude, m.altitude)


def _px4_gpos(m: Any) -> tuple[float, ...]:
    alt_e = float(getattr(m, "alt_ellipsoid", 0.0) or 0.0)
    return (m.lat, m.lon, float(m.alt), alt_e)


def _px4_gps(m: Any) -> tuple[float, ...] | None:
    if m.fix_type < 3:
        return None
    if hasattr(m, "latitude_deg"):  # PX4 >= 1.15
        return (m.latitude_deg, m.longitude_deg, m.altitude_msl_m, m.altitude_ellipsoid_m)
    return (m.lat / 1e7, m.lon / 1e7, m.alt / 1e3, m.alt_ellipsoid / 1e3)  # 1e-7 deg and mm


def _imu(m: Any) -> tuple[float, ...] | None:
    if m.orientation_covariance[0] == -1.0:  # REP 145: no orientation estimate
        return None
    o = m.orientation
    return (o.w, o.x, o.y, o.z)


def _wxyz(o: Any) -> tuple[float, ...]:
    return (o.w, o.x, o.y, o.z)


def _q4(q: Any) -> tuple[float, ...]:
    return (float(q[0]), float(q[1]), float(q[2]), float(q[3]))


def _range(m: Any) -> tuple[float, ...]:
    r = float(m.range)
    return (r if np.isfinite(r) and m.min_range <= r <= m.max_range else np.nan,)


def _px4_dist(m: Any) -> tuple[float, ...]:
    r = float(m.current_distance)
    ok = np.isfinite(r) and m.min_distance <= r <= m.max_distance and m.signal_quality != 0
    return (r if ok else np.nan,)


#: type -> the values one message contributes (None: no usable sample); for PX4_CAPTURE
#: ``seq, timestamp_utc``: the caller keeps the UTC stamp apart (see `scan`)
MESSAGE_VALUES: dict[str, Callable[[Any], tuple[float, ...] | None]] = {
    NAVSAT: _navsat,
    PX4_GPOS: _px4_gpos,
    PX4_GPS: _px4_gps,
    IMU: _imu,
    POSE: lambda m: _wxyz(m.pose.orientation),
    QUAT: lambda m: _wxyz(m.quaternion),
    QUAT_PLAIN: _wxyz,
    PX4_ATT: lambda m: _q4(m.q),
    PX4_GIMBAL: lambda m: (*_q4(m.q), float(m.device_flags)),
    RANGE: _range,
    PX4_DIST: _px4_dist,
    PX4_CAPTURE: lambda m: (float(m.seq), float(int(m.timestamp_utc))),
}


def message_stamp_ns(typ: str, msg: Any, log_ns: int) -> tuple[int, bool]:
    """(time of the sample, whether the receive time stood in for a zero header stamp)."""
    if typ not in STAMPED:
        return log_ns, False  # px4_msgs have no header: the receive time
    st = msg.header.stamp
    stamp = int(st.sec) * 1_000_000_000 + int(getattr(st, "nanosec", getattr(st, "nsec", 0)))
    return stamp_or_log(stamp, log_ns), stamp <= 0
