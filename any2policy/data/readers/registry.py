"""Pick the reader for a path: MCAP file, ROS 1 bag, ROS 2 bag folder, or plain episode folder.

Files are recognised by their magic bytes (extensions are only a hint), folders by what they hold:
``metadata.yaml`` makes a ROS 2 bag, the layout of ``docs/formats.md`` a plain episode folder.

Another format plugs in with one call (docs/extending.md, "A new recording format"):

    register_reader("csv", detect=lambda p: p.suffix == ".csv", open=CsvRecording)

after which `inspect`, `recipe` and `convert` read it like the built-in formats. Built-in formats are
tried first; registered ones in the order they were registered.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from any2policy.common.errors import DataError
from any2policy.data.readers.base import Recording

log = logging.getLogger(__name__)

MCAP_MAGIC = b"\x89MCAP0\r\n"
ROSBAG1_MAGIC = b"#ROSBAG V2.0\n"


@dataclass(frozen=True)
class ReaderEntry:
    """A recording format added with :func:`register_reader`."""

    kind: str
    detect: Callable[[Path], bool]  # is this file or folder one of mine? (cheap: a suffix, magic bytes)
    open: Callable[[Path], Recording]  # the Recording for it


READERS: dict[str, ReaderEntry] = {}
BUILTIN_KINDS = ("mcap", "rosbag1", "rosbag2", "folder")


def register_reader(kind: str, detect: Callable[[Path], bool], open: Callable[[Path], Recording]) -> None:
    """Teach `open_recording` (and with it inspect / recipe / convert) one more recording format."""
    if kind in BUILTIN_KINDS:
        raise ValueError(f"reader kind {kind!r} is built in")
    READERS[kind] = ReaderEntry(kind, detect, open)


def kind_of(path: Path) -> str | None:
    """"mcap" | "rosbag1" | "rosbag2" | "folder" | a registered kind | None (not a recording)."""
    path = Path(path)
    kind = _builtin_kind(path)
    if kind is None and path.exists():
        kind = next((r.kind for r in READERS.values() if r.detect(path)), None)
    return kind


def _builtin_kind(path: Path) -> str | None:
    if path.is_file():
        with open(path, "rb") as f:
            head = f.read(16)
        if head.startswith(MCAP_MAGIC):
            return "mcap"
        if head.startswith(ROSBAG1_MAGIC):
            return "rosbag1"
        if path.suffix == ".db3" and (path.parent / "metadata.yaml").is_file():
            return "rosbag2"
        return None
    if path.is_dir():
        if (path / "metadata.yaml").is_file():
            return "rosbag2"
        from any2policy.data.readers.folder_reader import is_episode_folder

        if is_episode_folder(path):
            return "folder"
    return None


def open_recording(path: str | Path) -> Recording:
    """Open `path` with the matching reader; a :class:`DataError` for anything that is no recording."""
    path = Path(path)
    if not path.exists():
        raise DataError("no such file or folder", file=str(path))
    # Readers decode video with PyAV, and a conversion encodes through lerobot right after opening:
    # FFmpeg's terminal log (libx264 statistics, decoder chatter) is off before either starts.
    from any2policy.common.log import quiet_libav

    quiet_libav()
    kind = kind_of(path)
    if kind == "mcap":
        from any2policy.data.readers.mcap_reader import McapRecording

        return McapRecording(path)
    if kind in ("rosbag1", "rosbag2"):
        from any2policy.data.readers.rosbag_reader import RosbagRecording

        try:
            return RosbagRecording(path.parent if path.suffix == ".db3" else path)
        except DataError as e:
            # A ROS 2 bag on mcap storage that rosbags cannot open (a killed recorder leaves no footer):
            # its one storage file is an MCAP, which the MCAP reader salvages.
            mcaps = sorted(path.glob("*.mcap")) if kind == "rosbag2" and path.is_dir() else []
            if len(mcaps) != 1:
                raise
            from any2policy.data.readers.mcap_reader import McapRecording

            log.warning("%s; reading its storage file %s with the MCAP reader", e, mcaps[0].name)
            return McapRecording(mcaps[0])
    if kind == "folder":
        from any2policy.data.readers.folder_reader import FolderRecording

        return FolderRecording(path)
    if kind in READERS:
        return READERS[kind].open(path)
    what = "file" if path.is_file() else "folder"
    raise DataError(f"not a recording: this {what} is neither an MCAP file, a ROS 1 bag, a ROS 2 bag folder "
                    "(metadata.yaml) nor an episode folder (docs/formats.md)", file=str(path))


def discover_recordings(path: Path) -> list[Path]:
    """Every recording at or under `path`, sorted: the path itself if it is one, else its descendants
    (a ROS 2 bag folder or episode folder counts as one recording; its files are not searched)."""
    path = Path(path)
    if kind_of(path) is not None:
        return [path]
    if not path.is_dir():
        raise DataError("no such file or folder" if not path.exists() else "not a recording", file=str(path))
    found: list[Path] = []
    for child in sorted(path.iterdir()):
        if child.name.startswith("."):
            continue
        if kind_of(child) is not None:
            found.append(child)
        elif child.is_dir():
            found.extend(discover_recordings(child))
    return found
