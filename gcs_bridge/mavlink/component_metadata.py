"""Component metadata, as PX4 serves it: what QGroundControl reads to describe parameters (and events).

PX4 answers MAV_CMD_REQUEST_MESSAGE for COMPONENT_METADATA (397) and the
deprecated COMPONENT_INFORMATION (395, which QGC still asks when 397 gets no
answer) with ``mftp://etc/extras/component_general.json.xz``: the *general*
metadata, which lists the other metadata files. Its parameter entry points to
``mftp://etc/extras/parameters.json.xz`` on the same FTP server. QGC downloads
both over MAVLink FTP, inflates the xz, and then shows each parameter with its
description, unit, range, default and named values. Its events entry points to
``mftp://etc/extras/all_events.json.xz``, the events metadata
(:func:`gcs_bridge.mavlink.health_events.events_metadata`) that QGC's and
MAVSDK's libevents need to read the health and arming check events.

Both files are generated here from the parameter definitions
(:data:`vehicle.params.PARAMS`), in the format QGC's CompInfoParam reads
(mavlink/component_metadata/parameter.schema.json's fields; ``"version": 1``,
the only version QGC accepts and PX4 writes, where the schema says 3). The
CRCs are PX4's (:mod:`gcs_bridge.mavlink.crc32`), computed over the same bytes
PX4's build computes them over: COMPONENT_METADATA.file_crc over the
*uncompressed* general JSON, the general file's ``fileCrc`` of the parameters
over the *compressed* ``parameters.json.xz``. QGC uses them as cache tags: a
changed parameter set gets a new CRC, so QGC downloads it again.

Every value goes on the wire as MAV_PARAM_TYPE_REAL32 (see
:mod:`gcs_bridge.mavlink.params`), so every parameter is ``"Float"`` here too;
integer-valued ones get ``decimalPlaces`` 0 and ``increment`` 1.

The bytes depend only on the definitions, so they are built once per
parameter set (:func:`metadata_for`) and one :class:`ComponentMetadata` (and its
file tree) is shared by every vehicle of a swarm.
"""

from __future__ import annotations

import functools
import json
import lzma
from dataclasses import dataclass
from decimal import Decimal

from gcs_bridge.mavlink.component_messages import (
    MAVLink_component_information_message,
    MAVLink_component_metadata_message,
)
from gcs_bridge.mavlink.crc32 import px4_crc32
from gcs_bridge.mavlink.ftp_files import FileTree
from gcs_bridge.mavlink.health_events import events_metadata
from vehicle.params import PARAMS, ParamDef

GENERAL_PATH = "etc/extras/component_general.json.xz"     # PX4's paths, so QGC's caches and logs read alike
PARAMETERS_PATH = "etc/extras/parameters.json.xz"
EVENTS_PATH = "etc/extras/all_events.json.xz"          # the health and arming check events (health_events)
MFTP_SCHEME = "mftp://"

COMP_METADATA_TYPE_GENERAL = 0
COMP_METADATA_TYPE_PARAMETER = 1
COMP_METADATA_TYPE_EVENTS = 4

PARAMETER_FILE_VERSION = 1     # QGC's CompInfoParam rejects any other
GENERAL_FILE_VERSION = 1

# PX4's group names for the prefixes PX4 shares with us; our own paper gains go together.
_GROUPS = (
    ("MQ_", "mavquad controller (paper)"),
    ("MPC_", "Multicopter Position Control"),
    ("MC_", "Multicopter Rate Control"),
    ("MIS_", "Mission"),
    ("RTL_", "Return Mode"),
    ("COM_", "Commander"),
    ("NAV_", "Commander"),
    ("BAT_", "Battery Calibration"),
)
_MAX_DECIMALS = 6


def group_of(name: str) -> str:
    for prefix, group in _GROUPS:
        if name.startswith(prefix):
            return group
    return name.split("_", 1)[0]


def _decimals(value: float) -> int:
    """Digits after the point that ``value`` needs (as written in the definition)."""
    exponent = Decimal(repr(float(value))).normalize().as_tuple().exponent
    return min(max(0, -int(exponent)), _MAX_DECIMALS)


def _number(value: float) -> int | float:
    return int(value) if float(value).is_integer() else float(value)


def parameter_entry(p: ParamDef) -> dict:
    """One parameter as QGC's FactMetaData::createFromJsonObject reads it."""
    entry: dict = {
        "name": p.name,
        "type": "Float",
        "shortDesc": p.description,
        "group": group_of(p.name),
        "default": _number(p.default),
        "min": _number(p.minimum),
        "max": _number(p.maximum),
    }
    if p.unit:
        entry["units"] = p.unit
    if p.integer:
        entry["decimalPlaces"] = 0
        entry["increment"] = 1
    else:
        entry["decimalPlaces"] = max(1, *(_decimals(v) for v in (p.default, p.minimum, p.maximum)))
    if p.values:
        entry["values"] = [{"value": _number(v), "description": text} for v, text in p.values]
    return entry


def parameter_metadata(definitions: tuple[ParamDef, ...] = PARAMS) -> dict:
    return {"version": PARAMETER_FILE_VERSION, "parameters": [parameter_entry(p) for p in definitions]}


def general_metadata(parameters_crc: int, events_crc: int) -> dict:
    return {
        "version": GENERAL_FILE_VERSION,
        "vendorName": "mavquad",
        "modelName": "mavquad virtual quadrotor",
        "metadataTypes": [
            {"type": COMP_METADATA_TYPE_PARAMETER, "uri": MFTP_SCHEME + PARAMETERS_PATH, "fileCrc": parameters_crc},
            {"type": COMP_METADATA_TYPE_EVENTS, "uri": MFTP_SCHEME + EVENTS_PATH, "fileCrc": events_crc},
        ],
    }


def _json_bytes(document: dict) -> bytes:
    return json.dumps(document, ensure_ascii=True).encode("ascii")


# PX4's build compresses with preset 9 (a 64 MiB dictionary: ~80 ms and hundreds of MiB to
# compress here, 64 MiB for a decoder to allocate). The files are a few kB, so a 64 KiB
# dictionary holds them whole: the same bytes out of the decoder, the same size, ~5 ms.
_XZ_FILTERS = [{"id": lzma.FILTER_LZMA2, "preset": 9, "dict_size": 1 << 16}]


def _xz(data: bytes) -> bytes:
    return lzma.compress(data, format=lzma.FORMAT_XZ, filters=_XZ_FILTERS)


@dataclass(frozen=True, slots=True)
class ComponentMetadata:
    """The metadata files of one parameter set, and the messages that point to them."""

    files: FileTree
    general_json: bytes            # uncompressed
    parameters_json: bytes         # uncompressed
    general_crc: int               # COMPONENT_METADATA.file_crc: over general_json
    parameters_crc: int            # the general file's fileCrc: over the .xz bytes
    events_json: bytes = b""       # uncompressed events metadata (health_events.events_metadata)
    events_crc: int = 0            # the general file's fileCrc of it: over the .xz bytes

    @property
    def general_uri(self) -> str:
        return MFTP_SCHEME + GENERAL_PATH

    def component_metadata(self, time_boot_ms: int) -> MAVLink_component_metadata_message:
        return MAVLink_component_metadata_message(time_boot_ms & 0xFFFFFFFF, self.general_crc,
                                                  self.general_uri.encode("ascii"))

    def component_information(self, time_boot_ms: int) -> MAVLink_component_information_message:
        """The deprecated message (395), as PX4 still sends it: no peripherals file."""
        return MAVLink_component_information_message(time_boot_ms & 0xFFFFFFFF, self.general_crc,
                                                     self.general_uri.encode("ascii"), 0, b"")


def metadata_for(definitions: tuple[ParamDef, ...] = PARAMS) -> ComponentMetadata:
    """The general and parameter metadata files of a parameter set (built once per set)."""
    return _build(tuple(definitions))


@functools.lru_cache(maxsize=8)
def _build(definitions: tuple[ParamDef, ...]) -> ComponentMetadata:
    parameters_json = _json_bytes(parameter_metadata(definitions))
    parameters_xz = _xz(parameters_json)
    parameters_crc = px4_crc32(parameters_xz)
    events_json = _json_bytes(events_metadata())
    events_xz = _xz(events_json)
    events_crc = px4_crc32(events_xz)
    general_json = _json_bytes(general_metadata(parameters_crc, events_crc))
    files = FileTree({GENERAL_PATH: _xz(general_json), PARAMETERS_PATH: parameters_xz, EVENTS_PATH: events_xz})
    return ComponentMetadata(files, general_json, parameters_json, px4_crc32(general_json), parameters_crc,
                             events_json, events_crc)
