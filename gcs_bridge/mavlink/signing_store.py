"""Where a vehicle keeps its MAVLink 2 signing key and timestamp.

The key file holds 64 hexadecimal characters (the 32-byte key, what
``--signing-key FILE`` names); the timestamp, in 10 us units since 2015, lives
beside it in ``<key file>.timestamp`` as decimal text. PX4 keeps both in one
40-byte binary file; text files are easier to make and check by hand
(``python -c "import secrets; print(secrets.token_hex(32))"``), and the key
file stays what the user wrote. Both are replaced atomically (temporary file,
fsync, rename) with mode 0600, as PX4's ``MavlinkSigningStorage`` does. An
all-zero key is no key (PX4's ``is_enabled``); turning signing off writes one.
Nothing here prints or reports a key: errors name the file, not its contents.
"""

from __future__ import annotations

import fcntl
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

KEY_LEN = 32


class SigningKeyError(ValueError):
    """A key file we cannot use; the message names the file, never its contents."""


def parse_key(text: str, where: str = "key") -> bytes | None:
    """64 hexadecimal characters (surrounding white space allowed) -> the 32-byte
    key, or None for an all-zero key (signing off)."""
    stripped = text.strip()
    if len(stripped) != 2 * KEY_LEN:
        raise SigningKeyError(f"{where}: expected {2 * KEY_LEN} hexadecimal characters, found {len(stripped)}")
    try:
        key = bytes.fromhex(stripped)
    except ValueError:
        raise SigningKeyError(f"{where}: not hexadecimal") from None
    return None if not any(key) else key


def _write_atomic(path: Path, data: bytes) -> None:
    """Write, fsync, rename: a reader sees the old file or the new one, mode 0600."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, 0o600)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    try:   # the rename itself survives a crash once the directory is synced
        dfd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    except OSError:
        pass


@dataclass(frozen=True, slots=True)
class KeyStore:
    """Where a vehicle keeps its key (hex text) and, beside it, its last
    timestamp (decimal text, ``<key file>.timestamp``). ``read_only``: a
    swarm's shared key (SETUP_SIGNING cannot replace it)."""

    key_path: Path
    read_only: bool = False

    @property
    def timestamp_path(self) -> Path:
        return self.key_path.with_name(self.key_path.name + ".timestamp")

    def load(self) -> tuple[bytes | None, int]:
        """(key or None, stored timestamp). A missing key file is no key; a
        malformed one raises SigningKeyError (before anything is bound)."""
        try:
            text = self.key_path.read_text(encoding="ascii", errors="replace")
        except FileNotFoundError:
            key = None
        except OSError as exc:
            raise SigningKeyError(f"{self.key_path}: {exc.strerror}") from None
        else:
            key = parse_key(text, str(self.key_path))
        return key, self.load_timestamp()

    def load_timestamp(self) -> int:
        try:
            text = self.timestamp_path.read_text(encoding="ascii").strip()
        except (OSError, UnicodeDecodeError):
            return 0
        return int(text) if text.isdigit() else 0

    def replace(self, key: bytes | None, timestamp: int) -> None:
        """Store a new key (None: signing off, written as zeros as PX4 does) and its timestamp."""
        _write_atomic(self.key_path, ((key or bytes(KEY_LEN)).hex() + "\n").encode("ascii"))
        self.save_timestamp(timestamp)

    def save_timestamp(self, timestamp: int) -> None:
        """Keep ``timestamp`` unless the file already holds a later one (the
        workers of a swarm share one file: the highest wins, as PX4's
        checkpoint; they take turns on a lock of the key file)."""
        try:
            lock = open(self.key_path, "rb")
        except OSError:
            lock = None
        try:
            if lock is not None:
                fcntl.flock(lock, fcntl.LOCK_EX)
            if self.load_timestamp() >= timestamp:
                return
            _write_atomic(self.timestamp_path, f"{timestamp}\n".encode("ascii"))
        finally:
            if lock is not None:
                lock.close()
