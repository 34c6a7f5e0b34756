"""A read-only file tree held in memory, for the MAVLink FTP server.

The vehicle has no file system to offer and must not expose the host's: the
FTP server serves only the bytes it was given, under the paths it was given
(``etc/extras/component_general.json.xz``, ...). Directories are implied by the
file paths. A client's path is read as PX4 reads it (relative to the server's
root, a leading ``/`` or none); ``.`` parts and repeated slashes are dropped,
and a path with a ``..`` part, a NUL or a byte that is not ASCII names nothing
(no traversal, no surprises from odd encodings).

A tree is immutable once built, so one tree serves every vehicle of a swarm
(the metadata bytes are built once per parameter set).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from enum import Enum
from types import MappingProxyType

from gcs_bridge.mavlink.crc32 import px4_crc32


class EntryKind(Enum):
    FILE = "F"        # PX4's kDirentFile: "F<name>\t<size>"
    DIRECTORY = "D"   # PX4's kDirentDir: "D<name>"


@dataclass(frozen=True, slots=True)
class DirEntry:
    name: str
    kind: EntryKind
    size_bytes: int = 0

    def encode(self) -> bytes:
        """The entry as ListDirectory sends it (without its terminating NUL)."""
        if self.kind is EntryKind.FILE:
            return f"F{self.name}\t{self.size_bytes}".encode("ascii")
        return f"D{self.name}".encode("ascii")


def split_path(raw: bytes | str) -> tuple[str, ...] | None:
    """A client's path as its parts, or None if it can name nothing here."""
    if isinstance(raw, str):
        try:
            raw = raw.encode("ascii")
        except UnicodeEncodeError:
            return None
    if b"\x00" in raw:
        return None
    try:
        text = raw.decode("ascii")
    except UnicodeDecodeError:
        return None
    parts = tuple(p for p in text.split("/") if p not in ("", "."))
    if ".." in parts:
        return None
    return parts


class FileTree:
    """Paths -> bytes, read-only. ``files``: path (``a/b/c.json``) -> content."""

    def __init__(self, files: Mapping[str, bytes]) -> None:
        tree: dict[tuple[str, ...], bytes] = {}
        dirs: dict[tuple[str, ...], dict[str, DirEntry]] = {(): {}}
        for path, content in files.items():
            parts = split_path(path)
            if not parts:
                raise ValueError(f"file path {path!r} is not a plain relative path")
            tree[parts] = bytes(content)
        for parts, content in tree.items():
            for depth in range(1, len(parts)):
                parent, name = parts[:depth - 1], parts[depth - 1]
                dirs.setdefault(parts[:depth], {})
                dirs.setdefault(parent, {})[name] = DirEntry(name, EntryKind.DIRECTORY)
            dirs.setdefault(parts[:-1], {})[parts[-1]] = DirEntry(parts[-1], EntryKind.FILE, len(content))
        for parts in tree:
            if parts in dirs:
                raise ValueError(f"{'/'.join(parts)!r} is both a file and a directory")
        self._files = MappingProxyType(tree)
        self._dirs = {d: tuple(sorted(entries.values(), key=lambda e: e.name)) for d, entries in dirs.items()}
        self._crcs = {parts: px4_crc32(content) for parts, content in tree.items()}

    def file(self, raw_path: bytes | str) -> bytes | None:
        parts = split_path(raw_path)
        return None if parts is None else self._files.get(parts)

    def crc32(self, raw_path: bytes | str) -> int | None:
        """PX4's CRC32 of a file (computed once, when the tree was built)."""
        parts = split_path(raw_path)
        return None if parts is None else self._crcs.get(parts)

    def listing(self, raw_path: bytes | str) -> tuple[DirEntry, ...] | None:
        """A directory's entries by name, or None if the path is not a directory."""
        parts = split_path(raw_path)
        return None if parts is None else self._dirs.get(parts)

    def is_directory(self, raw_path: bytes | str) -> bool:
        return self.listing(raw_path) is not None

    def exists(self, raw_path: bytes | str) -> bool:
        return self.file(raw_path) is not None or self.is_directory(raw_path)

    def paths(self) -> list[str]:
        return ["/".join(p) for p in self._files]


EMPTY_TREE = FileTree({})
