"""The params file: QGroundControl's ``.params`` format, read strictly, written atomically.

The format is what QGC writes from its Parameters page ("Tools > Save to file")
and reads back ("Load from file"): comment lines starting with ``#`` (QGC's
header names the vehicle, the stack and the column order), then one
tab-separated row per parameter::

    # Onboard parameters for Vehicle 1
    #
    # Stack: PX4 Pro
    # Vehicle: Multi-Rotor
    # Version: mavquad
    #
    # Vehicle-Id Component-Id Name Value Type
    1	1	MIS_TAKEOFF_ALT	2.5	9

Type is MAV_PARAM_TYPE (9: REAL32, what every mavquad parameter is). A file
saved here loads in QGC and the other way round.

Reading is strict, because the file decides how the vehicle flies: a row
without five fields, a number that does not parse, a non-finite value, a
parameter given twice, or a value outside its range is refused with the file
name and the line number (:class:`ParamsFileError`). A name this vehicle does
not have (a file saved from a real PX4) is skipped and reported, as QGC does.

Writing is atomic: the text goes to a temporary file in the same directory,
which is flushed and fsynced, renamed over the file, and the directory is
fsynced. A crash or SIGKILL at any point leaves the old file or the new one.

This module does file I/O for the vehicle's own parameters and nothing else: no
network, no threads (the coalescing saver is :mod:`vehicle.params_saver`).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path

from vehicle.params import ParameterError, ParameterStore

MAV_PARAM_TYPE_REAL32 = 9
_INTEGER_TYPES = frozenset(range(1, 9))      # UINT8 .. INT64
_FLOAT_TYPES = frozenset((9, 10))            # REAL32, REAL64
COLUMNS_HEADER = "# Vehicle-Id Component-Id Name Value Type"


class ParamsFileError(ValueError):
    """A params file that cannot be used; names the file and, where there is one, the line."""

    def __init__(self, path: str | os.PathLike, line: int | None, reason: str) -> None:
        self.path = str(path)
        self.line = line
        self.reason = reason
        where = self.path if line is None else f"{self.path}:{line}"
        super().__init__(f"{where}: {reason}")


@dataclass(frozen=True, slots=True)
class ParamsFileContents:
    """What a params file holds: values by name, and the rows that were skipped."""

    values: dict[str, float]
    skipped: tuple[str, ...] = field(default=())     # "line 12: unknown parameter 'FOO'"


def parse_params(text: str, path: str | os.PathLike = "<params>") -> ParamsFileContents:
    """Parse QGC ``.params`` text; raise ParamsFileError at the first bad line."""
    values: dict[str, float] = {}
    seen_at: dict[str, int] = {}
    skipped: list[str] = []
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        fields = raw.rstrip("\r\n").split("\t")
        if len(fields) != 5:
            raise ParamsFileError(path, number, f"expected 5 tab-separated fields (Vehicle-Id Component-Id "
                                                f"Name Value Type), found {len(fields)}")
        sysid_text, compid_text, name, value_text, type_text = (f.strip() for f in fields)
        for label, text_value in (("vehicle id", sysid_text), ("component id", compid_text)):
            if not text_value.isdigit() or not 0 <= int(text_value) <= 255:
                raise ParamsFileError(path, number, f"{label} must be 0..255, got {text_value!r}")
        if not type_text.isdigit() or int(type_text) not in _INTEGER_TYPES | _FLOAT_TYPES:
            raise ParamsFileError(path, number, f"type must be a MAV_PARAM_TYPE (1..10), got {type_text!r}")
        try:
            value = float(value_text)
        except ValueError:
            raise ParamsFileError(path, number, f"{name}: value is not a number: {value_text!r}") from None
        if not math.isfinite(value):
            raise ParamsFileError(path, number, f"{name}: value must be finite, got {value_text!r}")
        if int(type_text) in _INTEGER_TYPES and value != math.floor(value):
            raise ParamsFileError(path, number, f"{name}: type {type_text} is an integer, got {value_text!r}")
        try:
            definition = ParameterStore.definition(name)
        except ParameterError:
            skipped.append(f"line {number}: unknown parameter {name!r}")
            continue
        if name in seen_at:
            raise ParamsFileError(path, number, f"{name} given twice (first at line {seen_at[name]})")
        if not definition.minimum <= value <= definition.maximum:
            raise ParamsFileError(path, number, f"{name}: {value_text} is outside [{definition.minimum:g}, "
                                                f"{definition.maximum:g}] {definition.unit}")
        seen_at[name] = number
        values[name] = value
    return ParamsFileContents(values, tuple(skipped))


def format_value(value: float) -> str:
    """Shortest text that reads back as the same float (QGC reads any decimal form)."""
    if value == math.floor(value) and abs(value) < 1e15:
        return str(int(value))
    return repr(value)


def format_params(values: dict[str, float], *, sysid: int, compid: int = 1) -> str:
    """QGC ``.params`` text for ``values`` (in the given order), header included."""
    lines = [
        f"# Onboard parameters for Vehicle {sysid}",
        "#",
        "# Stack: PX4 Pro",
        "# Vehicle: Multi-Rotor",
        "# Version: mavquad",
        "#",
        COLUMNS_HEADER,
    ]
    lines += [f"{sysid}\t{compid}\t{name}\t{format_value(value)}\t{MAV_PARAM_TYPE_REAL32}"
              for name, value in values.items()]
    return "\n".join(lines) + "\n"


def read_params_file(path: str | os.PathLike) -> ParamsFileContents:
    """Read and parse a params file; an unreadable file is a ParamsFileError without a line."""
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise ParamsFileError(path, None, exc.strerror or str(exc)) from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data[: exc.start].count(b"\n") + 1
        raise ParamsFileError(path, line, "not UTF-8 text") from None
    return parse_params(text, path)


def write_atomic(path: str | os.PathLike, text: str) -> None:
    """Replace ``path`` with ``text`` so that a crash at any instant leaves the old file
    or the new one, whole: temporary file beside it, fsync, rename, fsync the directory."""
    target = Path(path)
    directory = target.parent
    tmp = directory / f".{target.name}.tmp"
    data = text.encode("utf-8")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    try:
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view):]
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, target)
    dir_fd = os.open(directory, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


@dataclass(frozen=True, slots=True)
class ParamsFile:
    """One vehicle's params file: where it is and the ids its rows carry."""

    path: Path
    sysid: int
    compid: int = 1

    def read(self) -> ParamsFileContents:
        return read_params_file(self.path)

    def write(self, values: dict[str, float]) -> None:
        write_atomic(self.path, format_params(values, sysid=self.sysid, compid=self.compid))

    def load_or_create(self) -> ParamsFileContents:
        """The file's contents; a missing file is first created from the defaults."""
        if not self.path.exists():
            self.write({p.name: p.default for p in ParameterStore.definitions()})
        return self.read()


def vehicle_params_path(directory: str | os.PathLike, vehicle_id: int) -> Path:
    """A swarm vehicle's params file in ``--params-dir``: ``vehicle-<id>.params``, id = 1 + instance."""
    return Path(directory) / f"vehicle-{vehicle_id}.params"


def open_store(file: ParamsFile, overrides: dict[str, float] | None = None) -> tuple[ParameterStore, ParamsFileContents]:
    """A store holding ``file``'s values (the file created from the defaults if missing)
    with the run's ``overrides`` on top. Raises ParamsFileError for the file and
    ParameterError for an override."""
    try:
        contents = file.load_or_create()
    except OSError as exc:
        raise ParamsFileError(file.path, None, f"cannot create it: {exc.strerror or exc}") from None
    return ParameterStore(overrides, stored=contents.values), contents
