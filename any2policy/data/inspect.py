"""`any2policy inspect PATH`: what a recording holds, in the spirit of `ros2 bag info` / `mcap info`.

    $ any2policy inspect ouster_os1_64.mcap
    file      ouster_os1_64.mcap  (MCAP, profile ros1)
    span      0.183 s  from 2020-06-22T13:40:42.605Z  (273 messages, 11 streams)
    metadata  (none)
    topic                        type                       encoding  count   rate Hz  start s   span s
    /os1_cloud_node/points       sensor_msgs/PointCloud2    ros1          2     10.14    0.052    0.099
    ...

A LeRobot dataset folder (one with `meta/info.json`) gets a summary instead: episodes, frames, splits
and every feature (a camera's codec from the v3 / v2.1 ``info`` or the v2.0 ``video_info``), with a
warning on videos whose decoded frames may depend on later frames. A v2.0 / v2.1 dataset is also checked
episode by episode (:func:`.lerobot_v2.check_v2`: each parquet and each camera's mp4 present, decodable
and long enough), and what `convert` would leave out is listed.

Counts, rates and spans come from the file's index when it has one (MCAP summary + message indexes,
ROS 1 bag index) and from a scan otherwise; nothing is decoded. A topic recorded on two channels
(e.g. ``/rosout`` from two publishers in an MCAP) is listed once per channel.

An intact-looking index says nothing about the data it points to, so the file's bytes are checked
too (``check=False`` / ``--no-check`` skips it): every record, chunk CRCs, the data section's and
summary's CRCs, indexes against records (:mod:`.readers.integrity`). A damaged file gets a
``damaged   at byte N of S: reason; ...`` line.
"""

from __future__ import annotations

import json
from collections import Counter
from datetime import UTC, datetime
from pathlib import Path

from any2policy.data.lerobot_v2 import V2_VERSIONS, check_v2, video_codec
from any2policy.data.readers import open_recording
from any2policy.data.readers.base import StreamInfo
from any2policy.data.writers.lerobot import video_leak

_KIND = {"McapRecording": "MCAP", "RosbagRecording": "bag", "FolderRecording": "episode folder"}


def _iso(t_ns: int) -> str:
    return datetime.fromtimestamp(t_ns / 1e9, tz=UTC).strftime("%Y-%m-%dT%H:%M:%S.%f")[:-3] + "Z"


def _fmt(x: float | None, digits: int = 3) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


def stream_rows(streams: list[StreamInfo], t0: int | None) -> list[list[str]]:
    rows = []
    for s in streams:
        start = None if s.start_ns is None or t0 is None else (s.start_ns - t0) / 1e9
        span = None if s.start_ns is None or s.end_ns is None else (s.end_ns - s.start_ns) / 1e9
        note = "" if s.extra.get("decodable", True) else "no decoder for this encoding"
        rows.append([s.name, s.type_name or "(no schema)", s.encoding, str(s.count), _fmt(s.rate_hz, 2),
                     _fmt(start), _fmt(span), note])
    return rows


def _table(rows: list[list[str]], right: set[int] = frozenset()) -> list[str]:
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    return ["  ".join(c.rjust(w) if i in right else c.ljust(w) for i, (c, w) in enumerate(zip(r, widths))).rstrip()
            for r in rows]


def dataset_text(root: Path, check: bool = True) -> str:
    """The summary `any2policy inspect DATASET` prints for a LeRobot dataset folder (`check`: decode a frame
    of every episode's videos of a v2 dataset)."""
    root = Path(root)
    info = json.loads((root / "meta" / "info.json").read_text())
    lines = [f"dataset   {root}  (LeRobot {info.get('codebase_version', '?')}, robot {info.get('robot_type') or '-'})",
             (f"episodes  {info.get('total_episodes', '?')}  ({info.get('total_frames', '?')} frames at "
              f"{info.get('fps', '?')} fps, {info.get('total_tasks', '?')} tasks)")]
    sidecar = root / "meta" / "any2policy" / "episodes.json"
    if sidecar.is_file():
        rows = json.loads(sidecar.read_text())
        rows = rows.values() if isinstance(rows, dict) else rows
        splits = Counter(str(r.get("split", "?")) for r in rows)
        lines.append("splits    " + ", ".join(f"{k} {v}" for k, v in sorted(splits.items())))
    table, leaks = [["feature", "dtype", "shape", ""]], []
    for name, feat in info.get("features", {}).items():
        vinfo = feat.get("info") or {}
        note = ""
        if feat.get("dtype") == "video":
            note = str(video_codec(feat) or "?") + (", depth (12-bit log-quantised)" if vinfo.get("is_depth_map") else "")
            why = video_leak(feat)
            note += f", LEAKS LATER FRAMES: {why}" if why else ", causal"
            if why:
                leaks.append(name)
        table.append([name, str(feat.get("dtype")), "x".join(str(d) for d in feat.get("shape", [])), note])
    lines += _table(table)
    if leaks:
        lines.append(f"warning   {len(leaks)} video feature(s) decode frames that depend on later frames, so a policy "
                     "can read the demonstrated future from them (docs/convert.md, \"Causal video\"); "
                     "re-convert with `video_causal: true` (the default)")
    if info.get("codebase_version") in V2_VERSIONS:
        lines += _v2_lines(root, check)
    return "\n".join(lines)


def _v2_lines(root: Path, decode: bool) -> list[str]:
    found = check_v2(root, decode=decode)
    n, ok = len(found.episodes), len(found.complete)
    lines = [f"episodes  {ok} of {n} complete (every parquet and camera video present"
             + (", decodable" if decode else ", not decoded: --no-check") + " and as long as the episode)"]
    for p in found.problems[:20]:
        lines.append(f"problem   {p}")
    if len(found.problems) > 20:
        lines.append(f"problem   ... and {len(found.problems) - 20} more")
    lines.append(f"upgrade   `any2policy convert {root} --out OUT` writes a LeRobot v3 dataset of the {ok} complete "
                 "episode(s)" + (", leaving the others out by name" if ok < n else ""))
    return lines


def inspect_text(path: Path, check: bool = True) -> str:
    """The table `any2policy inspect` prints: every stream with type, encoding, count, rate and span,
    then the recording's metadata records and its total span (for a LeRobot dataset: `dataset_text`).
    `check`: also check the file's bytes (module docstring)."""
    path = Path(path)
    if (path / "meta" / "info.json").is_file():
        return dataset_text(path, check)
    with open_recording(path) as rec:
        found = rec.check() if check else None
        read_damage = getattr(rec, "damaged", None)  # met while opening: the index is not used
        streams = rec.streams()
        metadata = rec.metadata()
        kind = _KIND.get(type(rec).__name__, type(rec).__name__)
        if kind == "MCAP":
            kind += f", profile {getattr(rec, 'profile', '') or '(none)'}"
        elif kind == "bag":
            kind = "ROS 1 bag" if getattr(rec, "is_ros1", False) else "ROS 2 bag folder"
        damaged = getattr(rec, "damaged", None)
    starts = [s.start_ns for s in streams if s.start_ns is not None]
    ends = [s.end_ns for s in streams if s.end_ns is not None]
    t0 = min(starts) if starts else None
    total = sum(s.count for s in streams)
    lines = [f"file      {path}  ({kind})"]
    if t0 is not None:
        lines.append(f"span      {(max(ends) - t0) / 1e9:.3f} s  from {_iso(t0)}  "
                     f"({total} messages, {len(streams)} streams)")
    else:
        lines.append(f"span      -  ({total} messages, {len(streams)} streams)")
    if damaged:
        where = "the readable part" if read_damage or found is None or not found.data_intact else "the data section"
        note = (f"counts are those of {where}" if read_damage or (found is not None and found.data_intact)
                else "counts come from the file's index, which may list messages that cannot be read")
        lines.append(f"damaged   {damaged.removeprefix('damaged ')}: {note}")
    if metadata:
        for name, values in metadata.items():
            keys = ", ".join(f"{k}={v}" for k, v in values.items()) if isinstance(values, dict) else str(values)
            lines.append(f"metadata  {name}: {keys}")
    else:
        lines.append("metadata  (none)")
    header = ["topic", "type", "encoding", "count", "rate Hz", "start s", "span s", ""]
    lines += _table([header] + stream_rows(streams, t0), right={3, 4, 5, 6})  # numbers right-aligned
    return "\n".join(lines)
