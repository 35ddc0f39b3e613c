"""Write ROS 1 / ROS 2 bags from rosbags messages, atomically.

A bag is written into a hidden temporary sibling (``.<name>.tmp-XXXX``) and
renamed into place on :meth:`BagWriter.close`, so a crashed export never
leaves a half-written bag under the final name. ROS 2 bags are folders
(``metadata.yaml`` + one ``.db3`` (sqlite3) or ``.mcap`` file); ROS 1 bags are a
single ``.bag`` file.

ROS 2 metadata versions: :data:`METADATA_VERSIONS` are the ones rosbags can write. rosbag2
reads its own version and older ones: version 8 is what ROS 2 Jazzy writes (Jazzy and newer
read it), version 9 that of newer rosbag2 releases (Kilted, Rolling). The default is 8, the
widest reach; see ``docs/ros.md`` for older releases such as Humble.
"""
from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path
from typing import Iterable, Mapping

from ..errors import ConfigError, DataFormatError
from .messages import gridmap_header
from .transforms import stamps_to_ns, time_to_ns
from .types import typestore

STORAGES = ("sqlite3", "mcap")
#: rosbag2 metadata versions the writer can produce (rosbags offers 8 and 9)
METADATA_VERSIONS = (8, 9)
#: default ROS 2 metadata version: 8, readable by ROS 2 Jazzy and every newer release
DEFAULT_METADATA_VERSION = 8


def check_bag_path(path, version: int) -> Path:
    """``path`` as a Path, or a ConfigError when its name does not fit the ROS version.

    A ROS 1 bag is one file named ``*.bag``; a ROS 2 bag is a folder whose name does not end
    in ``.bag`` (readers, ``monoforce ros info`` included, tell the two apart by that suffix).
    """
    path = Path(path)
    if version == 1 and path.suffix != ".bag":
        raise ConfigError(f"a ROS 1 bag must be named *.bag, got {str(path)!r}; use {str(path) + '.bag'!r}")
    if version == 2 and path.suffix == ".bag":
        raise ConfigError(f"{str(path)!r} ends in .bag, the name of a ROS 1 bag file; a ROS 2 bag is a folder: "
                          f"drop the suffix or write version=1")
    return path


def _stamp_of(msg) -> int | None:
    hdr = getattr(msg, "header", None)
    if hdr is None and msg.__msgtype__ == "grid_map_msgs/msg/GridMap":
        hdr = gridmap_header(msg)
    if hdr is None and msg.__msgtype__ == "tf2_msgs/msg/TFMessage" and msg.transforms:
        hdr = msg.transforms[0].header
    return None if hdr is None else time_to_ns(hdr.stamp)


class BagWriter:
    """Streaming bag writer: ``with BagWriter(path) as bag: bag.write("/terrain", msg)``.

    Args:
        path: final bag path (ROS 2: a folder; ROS 1: a ``.bag`` file).
        version: 2 (ROS 2, default) or 1 (ROS 1). Messages must come from
            :func:`monoforce.ros.typestore` of the same version.
        storage: ROS 2 storage plugin, ``"sqlite3"`` (default) or ``"mcap"``.
        overwrite: replace an existing bag at ``path`` (only after the new one is complete).
        metadata_version: ROS 2 ``metadata.yaml`` version, 8 (default: ROS 2 Jazzy and newer)
            or 9 (newer rosbag2 releases only); ignored for ROS 1.
    """

    def __init__(self, path, version: int = 2, storage: str = "sqlite3", overwrite: bool = False,
                 metadata_version: int = DEFAULT_METADATA_VERSION):
        if version not in (1, 2):
            raise ConfigError(f"version must be 1 or 2, got {version!r}")
        if storage not in STORAGES:
            raise ConfigError(f"storage must be one of {STORAGES}, got {storage!r}")
        if metadata_version not in METADATA_VERSIONS:
            raise ConfigError(f"metadata_version must be one of {METADATA_VERSIONS}, got {metadata_version!r}")
        self.path = check_bag_path(path, version)
        if self.path.exists() and not overwrite:
            raise FileExistsError(f"bag {self.path} already exists; pass overwrite=True (CLI: --overwrite) "
                                  "to replace it")
        self.version, self.storage = version, storage
        self.store = typestore(version)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmpdir = Path(tempfile.mkdtemp(prefix=f".{self.path.name}.tmp-", dir=self.path.parent))
        self._overwrite = overwrite
        if version == 2:
            from rosbags.rosbag2 import StoragePlugin, Writer

            plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
            self._tmp = self._tmpdir / "bag"
            self._writer = Writer(self._tmp, version=metadata_version, storage_plugin=plugin)
        else:
            from rosbags.rosbag1 import Writer

            self._tmp = self._tmpdir / "bag.bag"
            self._writer = Writer(self._tmp)
        self._writer.open()
        self._connections: dict[tuple[str, str], object] = {}
        self._closed = False
        self.counts: dict[str, int] = {}

    def write(self, topic: str, msg, stamp=None) -> None:
        """Write ``msg`` on ``topic`` at ``stamp`` (int ns / float s; default: the message's header stamp)."""
        if self._closed:
            raise DataFormatError(f"bag {self.path} is already closed")
        typ = msg.__msgtype__
        if self.store.types.get(typ) is None:
            raise ConfigError(f"message type {typ} is unknown to the ROS {self.version} type store")
        other = 3 - self.version
        if type(msg) is typestore(other).types.get(typ) and type(msg) is not self.store.types.get(typ):
            raise ConfigError(f"{typ} on {topic} was built for ROS {other} but this bag is ROS {self.version}; "
                              f"build it with ros_version={self.version}")
        if stamp is None:
            stamp = _stamp_of(msg)
            if stamp is None:
                raise ConfigError(f"{typ} on {topic} has no header; pass stamp=")
        ns = int(stamps_to_ns(stamp))
        key = (topic, typ)
        if key not in self._connections:
            self._connections[key] = self._writer.add_connection(topic, typ, typestore=self.store)
        if self.version == 2:
            data = self.store.serialize_cdr(msg, typ)
        else:
            data = self.store.serialize_ros1(msg, typ)
        self._writer.write(self._connections[key], ns, data)
        self.counts[topic] = self.counts.get(topic, 0) + 1

    def close(self) -> Path:
        """Finish the bag and move it to its final path; returns the path."""
        if self._closed:
            return self.path
        self._writer.close()
        self._closed = True
        backup = None
        if self.path.exists():  # overwrite=True: keep the old bag until the new one is in place
            backup = self._tmpdir / "old"
            os.replace(self.path, backup)
        os.replace(self._tmp, self.path)
        shutil.rmtree(self._tmpdir, ignore_errors=True)
        return self.path

    def abort(self) -> None:
        """Drop the partial bag; the final path is untouched."""
        if not self._closed:
            self._closed = True
            try:
                self._writer.close()
            except Exception:  # noqa: BLE001 - best effort, the files are deleted anyway
                pass
        shutil.rmtree(self._tmpdir, ignore_errors=True)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self.close()
        else:
            self.abort()


def write_bag(path, messages: Mapping[str, Iterable], version: int = 2, storage: str = "sqlite3",
              overwrite: bool = False, metadata_version: int = DEFAULT_METADATA_VERSION) -> Path:
    """Write whole topics into a new bag (atomically).

    Args:
        path: bag path (ROS 2 folder / ROS 1 ``.bag`` file).
        messages: topic -> iterable of messages or ``(stamp, message)`` pairs
            (stamp int ns / float s; bare messages use their header stamp), e.g.
            ``{"/monoforce/terrain": [gridmap_message(...)], "/monoforce/path": [path_message(...)]}``.
        version, storage, overwrite, metadata_version: see :class:`BagWriter`.
    Returns:
        the bag path.
    """
    items = []
    for topic, msgs in messages.items():
        for m in msgs:
            stamp, msg = m if isinstance(m, tuple) else (None, m)
            if stamp is None:
                stamp = _stamp_of(msg)
                if stamp is None:
                    raise ConfigError(f"{msg.__msgtype__} on {topic} has no header; give (stamp, msg) pairs")
            items.append((int(stamps_to_ns(stamp)), topic, msg))
    items.sort(key=lambda it: it[0])  # bags are read in time order; write them that way
    with BagWriter(path, version=version, storage=storage, overwrite=overwrite,
                   metadata_version=metadata_version) as bag:
        for ns, topic, msg in items:
            bag.write(topic, msg, stamp=ns)
    return Path(path)


def read_bag(path, topics=None) -> dict[str, list[tuple[int, object]]]:
    """Read a (small) ROS 1 or ROS 2 bag fully: topic -> ``[(bag stamp ns, message), ...]``.

    Messages are deserialized with the type definitions stored in the bag
    (falling back to monoforce's stores, which know grid_map_msgs).
    """
    from rosbags.highlevel import AnyReader

    path = Path(path)
    out: dict[str, list] = {}
    is1 = path.suffix == ".bag"
    with AnyReader([path], default_typestore=typestore(1 if is1 else 2)) as reader:
        conns = [c for c in reader.connections if topics is None or c.topic in topics]
        for conn, ns, raw in reader.messages(connections=conns):
            out.setdefault(conn.topic, []).append((ns, reader.deserialize(raw, conn.msgtype)))
    return out
