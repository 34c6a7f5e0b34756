"""Component metadata: the JSON QGC reads, generated from the parameter
definitions, validated against the MAVLink project's schemas; PX4's CRCs; the
messages that point to it; one copy of the bytes for a whole swarm."""

from __future__ import annotations

import json
import lzma
import subprocess
import sys
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from gcs_bridge.mavlink import component_messages
from gcs_bridge.mavlink.component_metadata import EVENTS_PATH, GENERAL_PATH, PARAMETERS_PATH, metadata_for
from gcs_bridge.mavlink.crc32 import px4_crc32
from gcs_bridge.mavlink.node import MavlinkNode, Peer
from gcs_bridge.mavlink.telemetry import GCS_RATES_HZ, ONBOARD_RATES_HZ, TelemetryContext
from vehicle.params import PARAMS, ParamDef, ParameterStore

jsonschema = pytest.importorskip("jsonschema")

DATA = Path(__file__).parent / "data" / "component_metadata"
REPO = Path(__file__).resolve().parents[1]


def schema(name: str) -> dict:
    return json.loads((DATA / f"{name}.schema.json").read_text())


def schema_errors(document: dict, name: str) -> list[str]:
    validator = jsonschema.Draft7Validator(schema(name))
    return sorted(f"{'/'.join(map(str, e.absolute_path))}: {e.message}" for e in validator.iter_errors(document))


def parameters_document() -> dict:
    m = metadata_for()
    return json.loads(lzma.decompress(m.files.file(PARAMETERS_PATH)))


def general_document() -> dict:
    m = metadata_for()
    return json.loads(lzma.decompress(m.files.file(GENERAL_PATH)))


def test_general_metadata_validates_and_points_to_the_parameters_with_their_crc():
    doc = general_document()
    assert schema_errors(doc, "general") == []
    entry, events = doc["metadataTypes"]
    assert entry["type"] == 1 and entry["uri"] == "mftp://" + PARAMETERS_PATH
    assert entry["fileCrc"] == px4_crc32(metadata_for().files.file(PARAMETERS_PATH))    # over the .xz, as PX4
    assert events["type"] == 4 and events["uri"] == "mftp://" + EVENTS_PATH               # COMP_METADATA_TYPE_EVENTS
    assert events["fileCrc"] == px4_crc32(metadata_for().files.file(EVENTS_PATH))


def test_parameter_metadata_validates_except_the_version_qgc_requires():
    doc = parameters_document()
    # QGC's CompInfoParam rejects any version but 1 (PX4 writes 1); the schema says >= 3.
    assert doc["version"] == 1
    assert schema_errors(doc, "parameter") == ["version: 1 is less than the minimum of 3"]
    assert schema_errors(dict(doc, version=3), "parameter") == []


def test_every_parameter_is_described_from_its_definition():
    entries = {e["name"]: e for e in parameters_document()["parameters"]}
    assert list(entries) == [p.name for p in PARAMS]
    for p in PARAMS:
        e = entries[p.name]
        assert e["type"] == "Float"             # every value goes on the wire as REAL32
        assert (e["default"], e["min"], e["max"]) == (p.default, p.minimum, p.maximum)
        assert e["shortDesc"] == p.description and e.get("units", "") == p.unit
        if p.integer:
            assert e["decimalPlaces"] == 0 and e["increment"] == 1
    kp = entries["MQ_ALT_KP"]
    assert kp["units"] == "N/m" and kp["default"] == 3.98 and kp["decimalPlaces"] == 2
    assert entries["MPC_TILTMAX_AIR"]["group"] == "Multicopter Position Control"
    assert [v["value"] for v in entries["NAV_RCL_ACT"]["values"]] == [0, 1, 2, 3]
    assert entries["COM_LOW_BAT_ACT"]["values"][1] == {"value": 2, "description": "Land mode"}


def test_crcs_are_px4s_over_the_bytes_px4_uses_and_change_with_the_parameter_set():
    m = metadata_for()
    assert m.general_crc == px4_crc32(lzma.decompress(m.files.file(GENERAL_PATH)))      # the uncompressed JSON
    assert m.files.crc32(GENERAL_PATH) == px4_crc32(m.files.file(GENERAL_PATH))         # what CalcFileCRC32 says
    other = metadata_for(PARAMS + (ParamDef("MQ_TEST", 1.0, 0.0, 2.0, "m", "a test parameter"),))
    assert other.parameters_crc != m.parameters_crc and other.general_crc != m.general_crc


def test_the_bytes_are_built_once_and_shared_by_every_vehicle():
    class Still:
        params = ParameterStore()

        def snapshot(self):
            raise AssertionError("not needed")

    nodes = [MavlinkNode(Still(), TelemetryContext(sysid=1 + i), {"gcs": GCS_RATES_HZ}) for i in range(3)]
    assert nodes[0].ftp.files is nodes[1].ftp.files is nodes[2].ftp.files is metadata_for().files
    assert nodes[0].ftp.server("gcs") is not nodes[1].ftp.server("gcs")      # sessions are each vehicle's


def test_the_generated_messages_are_pymavlinks_own_output_of_the_xml(tmp_path):
    out = tmp_path / "component_messages.py"
    xml = REPO / "gcs_bridge" / "mavlink" / "component_messages.xml"
    subprocess.run([sys.executable, "-m", "pymavlink.tools.mavgen", "--lang", "Python3", "--wire-protocol", "2.0",
                    "-o", str(out), xml.name], cwd=xml.parent, check=True, capture_output=True, timeout=120)
    assert out.read_text() == (xml.parent / "component_messages.py").read_text()
    # the CRC extras of MAVLink's C headers (MAVLINK_MSG_ID_COMPONENT_*_CRC)
    assert component_messages.MAVLink_protocol_version_message.crc_extra == 217
    assert component_messages.MAVLink_component_information_message.crc_extra == 0
    assert component_messages.MAVLink_component_metadata_message.crc_extra == 182
    assert component_messages.MAVLink_event_message.crc_extra == 160
    assert component_messages.MAVLink_current_event_sequence_message.crc_extra == 106
    assert component_messages.MAVLink_request_event_message.crc_extra == 33
    assert component_messages.MAVLink_response_event_error_message.crc_extra == 77


SYSID = 4
GCS = Peer("gcs", ("127.0.0.1", 14550))


def request_message(msgid: int):
    msg = mavlink2.MAVLink_command_long_message(SYSID, 1, 512, 0, msgid, 0, 0, 0, 0, 0, 0)
    parser = mavlink2.MAVLink(None)
    return parser.parse_char(msg.pack(mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)))


@pytest.mark.parametrize("msgid", [397, 395])
def test_request_message_answers_component_metadata_then_acks(msgid):
    class Still:
        params = ParameterStore()

    node = MavlinkNode(Still(), TelemetryContext(sysid=SYSID), {"gcs": GCS_RATES_HZ, "api": ONBOARD_RATES_HZ})
    out = node.handle(request_message(msgid), 12.5, GCS)
    assert [o.message.get_type() for o in out][1] == "COMMAND_ACK" and out[1].message.result == 0
    m = out[0].message
    assert m.id == msgid and out[0].to == GCS and m.time_boot_ms == 12500
    uri, crc = (m.uri, m.file_crc) if msgid == 397 else (m.general_metadata_uri, m.general_metadata_file_crc)
    assert uri == "mftp://etc/extras/component_general.json.xz" and crc == metadata_for().general_crc
