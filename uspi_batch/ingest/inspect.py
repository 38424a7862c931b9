"""The inspect step: what a source or a flight workspace holds, and what is missing.

`inspect_path(path)` returns a JSON-ready dict:

- ``kind``, ``format``, ``clock``, ``vertical_datum``, ``time_span`` (first/last ns, duration,
  ISO UTC when the clock is UNIX);
- ``topics``: every topic / message type / ULog topic with its count, rate and gaps
  (``count`` from the bag index for topics not read);
- ``vehicles``: per `system_id`, what each signal provides (``position``, ``attitude``,
  ``gimbal``, ``range`` with valid returns) as count, rate, span and gaps;
- ``frames`` per sensor and ``cameras`` (intrinsics found);
- ``home`` / ``origin`` and how the origin would be (or was) chosen;
- ``lost_messages`` / ``loss_reasons``;
- ``missing``: for ``locate`` and ``mosaic``, what the data lacks and the option that
  supplies it;
- ``heading`` (workspaces): per sensor, the camera yaw the frames' motion implies against the
  telemetry's (`uspi_batch.mosaic.inspect_heading`: at most 8 frame pairs at 640 px);
- ``mosaic_plan`` (workspaces): what ``mosaic`` will do: poses from telemetry, attitude
  recorded or ``--assume-nadir`` needed, each sensor's camera calibrated or not (``flags``
  needed, ``why``).

A bag without a position topic, or a ULog / tlog without position, is still inspected
(ingest refuses it; inspect says why). `render_text` turns the dict into rich tables.
"""

from __future__ import annotations

import io
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pandas as pd

from uspi_batch import log
from uspi_batch.errors import IngestError
from uspi_batch.fileio import quote, write_text_atomic
from uspi_batch.geometry.camera import Camera
from uspi_batch.ingest import detect_kind, reader_for
from uspi_batch.ingest._edge import series_stats
from uspi_batch.ingest.geotagged import read_geotagged
from uspi_batch.ingest.images import SUFFIXES, read_images
from uspi_batch.ingest.rosbag import read_bag
from uspi_batch.ingest.source import SourceData
from uspi_batch.ingest.telemetry_csv import read_source
from uspi_batch.ingest.tlog import read_tlog_file
from uspi_batch.ingest.ulog import read_ulog_file
from uspi_batch.ingest.video import read_video
from uspi_batch.mosaic import inspect_heading
from uspi_batch.workspace import ATTITUDE_COLS, GIMBAL_COLS, MANIFEST, FlightWorkspace

SIGNALS = {"position": ("lat_deg", "lon_deg"), "attitude": ATTITUDE_COLS, "gimbal": GIMBAL_COLS}


def _iso(t_ns: int | None, clock: str) -> str | None:
    if t_ns is None or clock != "unix":
        return None
    return pd.Timestamp(int(t_ns), unit="ns", tz="UTC").isoformat()


def signals(tel: pd.DataFrame, gap_s: float = 1.0) -> list[dict[str, Any]]:
    """Per vehicle, the count / rate / span / gaps of each signal group."""
    out: list[dict[str, Any]] = []
    if not len(tel):
        return out
    for sid, grp in tel.groupby("system_id", sort=True):
        v: dict[str, Any] = {"system_id": int(sid)}
        for name, cols in SIGNALS.items():
            have = [c for c in cols if c in grp]
            mask = (
                grp[have].notna().all(axis=1)
                if len(have) == len(cols)
                else pd.Series(False, index=grp.index)
            )
            v[name] = series_stats(grp.loc[mask, "t_ns"].to_numpy(), gap_s)
        rng = grp[grp["has_range"].astype(bool)] if "has_range" in grp else grp.iloc[:0]
        r = series_stats(rng["t_ns"].to_numpy(), 0.5)
        r["valid"] = int(rng["range_m"].notna().sum()) if len(rng) else 0
        v["range"] = r
        out.append(v)
    return out


def missing_for(
    vehicles: list[dict[str, Any]], frames: dict[str, int], cameras: list[str], home: bool
) -> dict[str, list[str]]:
    """What `locate` and `mosaic` would lack, with the option that supplies it."""

    def has(sig: str) -> bool:
        return any(v.get(sig, {}).get("count", 0) for v in vehicles)

    locate: list[str] = []
    mosaic: list[str] = []
    if not has("position"):
        locate.append("position (GPS) telemetry: nothing can be located")
        mosaic.append("position (GPS) telemetry")
    if not has("attitude"):
        locate.append("vehicle attitude: locate reports no_attitude")
        mosaic.append("vehicle attitude (or --assume-nadir)")
    if not has("gimbal"):
        locate.append("gimbal attitude (give --gimbal-fixed R,P,Y at ingest for a fixed mount)")
        mosaic.append("gimbal attitude (or --gimbal-fixed R,P,Y at ingest)")
    sensors = sorted(frames)
    no_cam = [s for s in sensors if s not in cameras]
    if not sensors:
        mosaic.append("frames (--video or --images at ingest)")
        if not cameras:
            locate.append("a camera model (--camera CAM.yaml or --hfov-deg at ingest)")
    elif no_cam:
        locate.append(f"camera intrinsics for {no_cam} (--camera CAM.yaml or --hfov-deg)")
        mosaic.append(f"camera intrinsics for {no_cam} (--camera CAM.yaml or --hfov-deg)")
    if not any(v.get("range", {}).get("valid", 0) for v in vehicles):
        locate.append("valid range returns (optional: without them only ray_nominal estimates)")
    if not home:
        locate.append(
            "a home position (optional: the origin will be the first position sample; --origin overrides)"
        )
    return {"locate": locate, "mosaic": mosaic}


def mosaic_plan(
    vehicles: list[dict[str, Any]],
    frames: dict[str, int],
    cameras: dict[str, Camera],
    gimbal_fixed: bool,
) -> dict[str, Any]:
    """What `mosaic` will do with a workspace: where its poses come from, and the flags the
    data needs (``flags``) or would gain from (``advice``), with the reason of each."""

    def has(sig: str) -> bool:
        return any(v.get(sig, {}).get("count", 0) for v in vehicles)

    plan: dict[str, Any] = {"poses": None, "attitude": None, "cameras": {}, "flags": [], "why": []}
    if not has("position"):
        plan["why"].append("no position telemetry: mosaic cannot place the frames")
        return plan
    # `mosaic --poses auto` (mosaic/sfm.py): telemetry with a recorded attitude, else
    # structure from motion on the accepted frames placed on the GPS track.
    if has("attitude") and (has("gimbal") or gimbal_fixed):
        plan["poses"] = "telemetry"
        plan["attitude"] = "recorded"
        plan["why"].append(
            "poses from telemetry: GPS positions and the recorded vehicle and gimbal attitude "
            "(adjustment prior 1 deg; --poses sfm takes them from the images instead)"
        )
    else:
        plan["poses"] = "sfm"
        plan["attitude"] = "assume_nadir"
        plan["flags"].append("--assume-nadir")
        lacking = "vehicle attitude" if not has("attitude") else "gimbal attitude"
        plan["why"].append(
            f"poses from the images (no {lacking}): structure from motion (pycolmap) on the "
            "accepted frames, placed on the GPS track (the camera's clock offset found with "
            "it); --assume-nadir needed as the first guess (camera straight down, heading from "
            "the GPS track) and for frames SfM cannot place; --poses telemetry keeps the guess"
        )
    for sensor in sorted(frames):
        cam = cameras.get(sensor)
        if cam is None:
            plan["cameras"][sensor] = "none"
            plan["flags"].append("--estimate-hfov")
            plan["why"].append(
                f"{sensor}: no camera model: --estimate-hfov needed (field of view from the "
                "frames against the GPS track, nadir flights) or --hfov-deg H"
            )
        elif np.any(np.asarray(cam.dist, dtype=np.float64) != 0.0):
            plan["cameras"][sensor] = "calibrated"
            plan["why"].append(f"{sensor}: calibrated camera (with distortion) used as it is")
        else:
            plan["cameras"][sensor] = "uncalibrated"
            plan["why"].append(
                f"{sensor}: camera model without distortion (from EXIF or --hfov-deg): "
                "--estimate-hfov measures the field of view from the frames on nadir flights"
                + (
                    "; with poses from the images its focal length and radial distortion are "
                    "refined with them"
                    if plan["poses"] == "sfm"
                    else ""
                )
            )
    plan["flags"] = list(dict.fromkeys(plan["flags"]))
    return plan


def _topics(data: SourceData) -> list[dict[str, Any]]:
    info = data.info
    rows: list[dict[str, Any]] = []
    if data.kind == "rosbag":
        sel = info.get("selected", {})
        for name, t in sorted(info.get("topics", {}).items()):
            row = {"name": name, "type": t["type"], "count": t["count"]}
            if name in sel:
                s = sel[name]
                row.update(
                    role=s.get("role"),
                    rate_hz=s.get("rate_hz"),
                    span_s=s.get("span_s"),
                    max_gap_s=s.get("max_gap_s"),
                    gap_count=s.get("gap_count", 0),
                    non_monotonic=s.get("non_monotonic", 0),
                    duplicated=s.get("duplicated", 0),
                )
            rows.append(row)
    elif data.kind in ("ulog", "tlog", *SELF_CONTAINED_KINDS):
        key = "topics" if data.kind == "ulog" else "messages"
        for name, s in sorted(info.get(key, {}).items()):
            rows.append(
                {
                    "name": name,
                    "count": s.get("count"),
                    "rate_hz": s.get("rate_hz"),
                    "span_s": s.get("span_s"),
                    "max_gap_s": s.get("max_gap_s"),
                    "gap_count": s.get("gap_count", 0),
                    "non_monotonic": s.get("non_monotonic", 0),
                    "duplicated": s.get("duplicated", 0),
                }
            )
    return rows


#: readers that need no ingest options to show what a source holds
SELF_CONTAINED_KINDS = ("dji_srt", "dji_video", "klv", "dataflash")


def _camera_summary(c: Camera, distortion: bool) -> dict[str, Any]:
    """Image size and intrinsics as `inspect` prints them (distortion for a source's own)."""
    out: dict[str, Any] = {
        "width_px": c.width_px,
        "height_px": c.height_px,
        "fx": c.fx,
        "fy": c.fy,
        "cx": c.cx,
        "cy": c.cy,
    }
    if distortion:
        out["distortion_model"] = c.distortion_model
        out["dist"] = [float(x) for x in np.asarray(c.dist).ravel()]
    return out


def _read_for_inspect(path: Path) -> SourceData:
    bag_folder = (
        (path / "metadata.yaml").is_file() or any(path.glob("*.db3")) or any(path.glob("*.mcap"))
    )
    if (
        path.is_dir()
        and not bag_folder
        and any(p.suffix.lower() in SUFFIXES for p in path.iterdir())
    ):
        try:  # photos that carry their position are a source of their own
            return read_geotagged(path, None)
        except IngestError:
            pass
        return read_images(
            path, SimpleNamespace(sensor=None, frames_csv=None, exif_utc_offset_h=None)
        )
    kind = detect_kind(path)
    if kind == "rosbag":
        return read_bag(path, require_position=False)
    if kind == "ulog":
        return read_ulog_file(path, all_topics=True)
    if kind == "tlog":
        return read_tlog_file(path)
    if kind == "video":
        # Relative times: the first frame at 0 (inspect has no clock to put it on).
        d = read_video(path, SimpleNamespace(time_offset_s=0.0, sensor=None))
        d.clock = "video_relative"
        return d
    if kind in SELF_CONTAINED_KINDS:
        return reader_for(kind)(path, None)

    return read_source(path, None)


def inspect_source(path: Path) -> dict[str, Any]:
    """Inspect one source file or folder."""
    data = _read_for_inspect(path)
    tel = data.telemetry
    t = (
        np.concatenate([tel["t_ns"].to_numpy(), data.frames["t_ns"].to_numpy()])
        if len(data.frames)
        else tel["t_ns"].to_numpy()
    )
    if data.kind == "rosbag" and data.info.get("start_ns") is not None and not len(t):
        t = np.array([data.info["start_ns"], data.info["end_ns"]], dtype=np.int64)
    start, end = (int(t.min()), int(t.max())) if len(t) else (None, None)
    vehicles = signals(tel)
    frames = (
        {str(k): int(v) for k, v in data.frames["sensor"].value_counts().items()}
        if len(data.frames)
        else {}
    )
    out: dict[str, Any] = {
        "path": str(path),
        "kind": data.kind,
        "format": data.info.get("format", data.kind),
        "clock": data.clock,
        "vertical_datum": data.vertical_datum if len(tel) else None,
        "gimbal_frame": data.gimbal_frame,
        "time_span": {
            "start_ns": start,
            "end_ns": end,
            "duration_s": (end - start) / 1e9 if start is not None and end is not None else None,
            "start_utc": _iso(start, data.clock),
            "end_utc": _iso(end, data.clock),
        },
        "topics": _topics(data),
        "vehicles": vehicles,
        "frames": frames,
        "cameras": {name: _camera_summary(c, True) for name, c in data.cameras.items()},
        "home": None if data.home is None else data.home.as_dict(),
        "origin_choice": "home_position"
        if data.home is not None
        else "first_sample (assumes the flight starts on the ground; --origin overrides)",
        "capture_events": 0 if data.capture_events is None else len(data.capture_events),
        "lost_messages": data.lost_messages,
        "loss_reasons": data.loss_reasons,
        "missing": missing_for(vehicles, frames, list(data.cameras), data.home is not None),
    }
    if data.kind == "rosbag":
        out["topic_choice"] = data.info.get("vehicles")
        if not any(v.get("position", {}).get("count", 0) for v in vehicles):
            out["ingest"] = (
                "refused: the bag has no position topic (sensor_msgs/NavSatFix or px4_msgs/VehicleGlobalPosition)"
            )
    if data.kind == "tlog":
        out["link_loss_packets"] = data.info.get("link_loss_packets", 0)
    if data.kind == "ulog":
        out["dropouts"] = data.info.get("dropouts")
        out["utc_offset_us"] = data.info.get("utc_offset_us")
    out["_frames_table"] = data.frames
    return out


def _matching_summary(m: dict[str, Any] | None) -> dict[str, Any] | None:
    """The photo/camera-event matching without its per-pair lists (flight.json has them)."""
    if not m:
        return None
    return {k: v for k, v in m.items() if k not in ("pairs", "files")}


def inspect_workspace(path: Path) -> dict[str, Any]:
    """Inspect a flight workspace written by ingest."""

    ws = FlightWorkspace.open(path)
    man = ws.manifest
    tel = ws.telemetry
    frames = ws.frames
    clock = str(man.get("clock", "unix"))
    span = man.get("time_span_ns") or [None, None]
    vehicles = signals(tel, float(man.get("max_gap_s", 1.0)))
    fcount = (
        {str(k): int(v) for k, v in frames["sensor"].value_counts().items()} if len(frames) else {}
    )
    status = (
        {str(k): int(v) for k, v in frames["telemetry_status"].value_counts().items()}
        if len(frames) and "telemetry_status" in frames
        else {}
    )
    gimbal_fixed = man.get("gimbal_fixed_rpy_deg") is not None
    miss = missing_for(vehicles, fcount, (ws.cameras and list(ws.cameras)) or [], True)
    if gimbal_fixed:
        miss = {k: [m for m in v if not m.startswith("gimbal")] for k, v in miss.items()}
    return {
        "path": str(path),
        "kind": "workspace",
        "format": f"flight workspace v{man.get('format_version')}",
        "clock": clock,
        "vertical_datum": ws.vertical_datum,
        "gimbal_frame": ws.gimbal_frame,
        "time_span": {
            "start_ns": span[0],
            "end_ns": span[1],
            "duration_s": (span[1] - span[0]) / 1e9 if span[0] is not None else None,
            "start_utc": _iso(span[0], clock),
            "end_utc": _iso(span[1], clock),
        },
        "sources": [
            {"path": s.get("path"), "kind": s.get("kind"), "size_bytes": s.get("size_bytes")}
            for s in man.get("sources", [])
        ],
        "origin": man.get("origin"),
        "time_offset": man.get("time_offset"),
        "camera_matching": _matching_summary(man.get("camera_matching")),
        "vehicles": vehicles,
        "frames": fcount,
        "frame_status": status,
        "cameras": {name: _camera_summary(c, False) for name, c in ws.cameras.items()},
        "gaps": man.get("gaps", []),
        "timestamp_problems": man.get("timestamp_problems", []),
        "lost_messages": man.get("lost_messages", 0),
        "loss_reasons": [r for x in man.get("read_losses", []) for r in x.get("reasons", [])],
        "warnings": man.get("warnings", []),
        "missing": miss,
        "mosaic_plan": mosaic_plan(vehicles, fcount, ws.cameras, gimbal_fixed),
        "heading": inspect_heading(ws),
        "_frames_table": frames,
    }


def inspect_path(path: Path) -> dict[str, Any]:
    """Inspect a source or a workspace (a folder with flight.json)."""
    if path.is_dir() and (path / MANIFEST).is_file():
        return inspect_workspace(path)
    if not path.exists():
        raise IngestError(f"{quote(path)}: no such file or folder")
    return inspect_source(path)


def frames_csv_text(frames: pd.DataFrame) -> str:
    """A frames table as the Frames CSV (``file, time_s, sensor``), times exact to the ns."""
    if not len(frames):
        return "file,time_s,sensor\n"
    t = frames["t_ns"].to_numpy(dtype=np.int64)
    sec, ns = np.divmod(t, 1_000_000_000)
    time_s = [f"{s}.{n:09d}" for s, n in zip(sec.tolist(), ns.tolist(), strict=True)]
    df = pd.DataFrame(
        {
            "file": frames["file"].astype(str),
            "time_s": time_s,
            "sensor": frames["sensor"].astype(str),
        }
    )
    buf = io.StringIO()
    df.to_csv(buf, index=False)
    return buf.getvalue()


def run_inspect(path: Path, frames_csv: Path | None = None) -> dict[str, Any]:
    """The step behind `uspi-batch inspect`: the report dict (JSON-ready, frames table removed)."""
    report = inspect_path(path)
    frames = report.pop("_frames_table")
    if frames_csv is not None:
        write_text_atomic(frames_csv, frames_csv_text(frames))
        report["frames_csv"] = str(frames_csv)
    report["warnings"] = report.get("warnings", []) + [
        w for w in log.take_warnings() if w not in report.get("warnings", [])
    ]
    return report


def _fmt(x: Any, nd: int = 2) -> str:
    if x is None:
        return "-"
    if isinstance(x, float):
        return f"{x:.{nd}f}"
    return str(x)


def render_text(report: dict[str, Any]) -> str:
    """The report as rich tables (plain text when not on a terminal)."""
    # rich is imported only when a table is printed (start-up of scripted runs).
    from rich.console import Console

    # rich is imported only when a table is printed (start-up of scripted runs).
    from rich.table import Table

    buf = io.StringIO()
    con = Console(file=buf, width=140, force_terminal=False, color_system=None)
    ts = report["time_span"]
    con.print(
        f"{report['path']}: {report['format']} (clock {report['clock']}, datum {report.get('vertical_datum') or '-'}, gimbal frame {report.get('gimbal_frame') or '-'})"
    )
    con.print(
        f"time span: {ts.get('start_utc') or ts.get('start_ns')} .. {ts.get('end_utc') or ts.get('end_ns')} ({_fmt(ts.get('duration_s'))} s)"
    )
    if report.get("topics"):
        tab = Table(title="topics / messages")
        for c in (
            "name",
            "type/role",
            "count",
            "rate Hz",
            "span s",
            "max gap s",
            "gaps",
            "back/dup",
        ):
            tab.add_column(c)
        for r in report["topics"]:
            tab.add_row(
                r["name"],
                (r.get("type") or "") + (f" [{r['role']}]" if r.get("role") else ""),
                _fmt(r.get("count")),
                _fmt(r.get("rate_hz")),
                _fmt(r.get("span_s")),
                _fmt(r.get("max_gap_s")),
                _fmt(r.get("gap_count")),
                f"{r.get('non_monotonic') or 0}/{r.get('duplicated') or 0}"
                if r.get("span_s") is not None
                else "-",
            )
        con.print(tab)
    if report.get("vehicles"):
        tab = Table(title="what each vehicle provides")
        for c in ("system", "signal", "count", "rate Hz", "span s", "max gap s", "gaps", "valid"):
            tab.add_column(c)
        for v in report["vehicles"]:
            for sig in ("position", "attitude", "gimbal", "range"):
                s = v.get(sig, {})
                tab.add_row(
                    str(v["system_id"]),
                    sig,
                    _fmt(s.get("count")),
                    _fmt(s.get("rate_hz")),
                    _fmt(s.get("span_s")),
                    _fmt(s.get("max_gap_s")),
                    _fmt(s.get("gap_count")),
                    _fmt(s.get("valid")) if sig == "range" else "",
                )
        con.print(tab)
    if report.get("frames"):
        con.print(
            "frames: "
            + ", ".join(f"{k}: {v}" for k, v in report["frames"].items())
            + (f" (status {report['frame_status']})" if report.get("frame_status") else "")
        )
    con.print(
        "cameras: "
        + (
            ", ".join(
                f"{k} {c['width_px']}x{c['height_px']} fx={c['fx']:.1f}"
                for k, c in report.get("cameras", {}).items()
            )
            or "none"
        )
    )
    for key, t in (report.get("time_offset") or {}).items():
        if t.get("applied"):
            extra = (
                f", correlation {t['correlation']:.2f}"
                if t.get("correlation") is not None
                else f", residual {t.get('residual_s', 0.0):.3f} s"
            )
            con.print(
                f"time offset {key}: {t['offset_s']:+.3f} s (1-sigma {t['sigma_s']:.3f} s, "
                f"{t['method']}, {t.get('pairs')} pairs{extra})"
            )
        else:
            con.print(f"time offset {key}: not estimated ({t.get('note', '')})")
    cm = report.get("camera_matching")
    if cm:
        con.print(
            f"photos matched to camera events: {cm['matched']} of {cm['photos']} photos, "
            f"{cm['events']} events ({cm['method']}), offset {cm['offset_s']:+.3f} s"
        )
    if report.get("origin"):
        o = report["origin"]
        con.print(
            f"origin: {o['lat_deg']:.9f}, {o['lon_deg']:.9f}, {o['alt_m']:.4f} m (from {o.get('how')})"
        )
    elif report.get("home"):
        h = report["home"]
        con.print(f"home position: {h['lat_deg']:.9f}, {h['lon_deg']:.9f}, {h['alt_m']:.4f} m")
    else:
        con.print(f"origin: {report.get('origin_choice', '-')}")
    if report.get("lost_messages"):
        con.print(
            f"lost messages: {report['lost_messages']} ({'; '.join(report.get('loss_reasons', []))})"
        )
    if report.get("kind") == "workspace":
        # what ingest warned of (the first-sample origin among them), kept in the manifest
        for w in report.get("warnings", []):
            con.print(f"ingest warned: {w}")
    if report.get("ingest"):
        con.print(f"ingest: {report['ingest']}")
    for step in ("locate", "mosaic"):
        items = report.get("missing", {}).get(step, [])
        con.print(f"missing for {step}: " + ("nothing" if not items else "; ".join(items)))
    plan = report.get("mosaic_plan")
    if plan:
        flags = " ".join(plan["flags"]) or "no extra flags"
        con.print(f"mosaic will: {'; '.join(plan['why'])} ({flags})")
    for sensor, h in (report.get("heading") or {}).items():
        d = h.get("discrepancy_deg")
        if d is not None and np.isfinite(d):  # measured on enough pairs
            tail = (
                ": mosaic (--heading-from auto, the default) takes every frame's camera yaw "
                "from the images (the track's heading is a guess)"
                if h.get("auto_takes_images") and h.get("against") == "track"
                else ": mosaic (--heading-from auto, the default) takes the images' heading"
                if h.get("auto_takes_images")
                else ": mosaic warns; --heading-from images takes the images' heading"
                if h["warning"]
                else ""
            )
            con.print(f"heading check: {h['message']}{tail}")
        else:
            con.print(
                f"heading check: {sensor}: {h['pairs']} of {h['tried']} frame pairs measured, too few to judge"
            )
    return buf.getvalue()
