"""Component metadata over loopback, with real clients, from a real vehicle process.

* pymavlink's MAVFTP (what MAVProxy's ``ftp`` module drives): REQUEST_MESSAGE
  COMPONENT_METADATA, then list, get the general metadata its URI names, get
  the parameter metadata the general file names, CRC32; both JSON files are
  validated against the MAVLink schemas.
* MAVSDK 4.1's ComponentMetadata plugin: it asks COMPONENT_METADATA itself,
  downloads and inflates both files over FTP and hands out the parameter JSON.

Every wait is bounded in wall time. Instances 5 (pymavlink), 6 (MAVSDK) and 7 (MAVProxy).
"""

from __future__ import annotations

import asyncio
import json
import logging
import lzma
import re
import time
from pathlib import Path

import pytest
from pymavlink import mavftp, mavutil

from gcs_bridge.mavlink import component_messages
from gcs_bridge.mavlink.component_metadata import metadata_for
from gcs_bridge.mavlink.crc32 import px4_crc32
from vehicle.params import PARAMS

jsonschema = pytest.importorskip("jsonschema")
DATA = Path(__file__).parent / "data" / "component_metadata"


def validate(document: dict, name: str, allowed: set[str] = frozenset()) -> None:
    validator = jsonschema.Draft7Validator(json.loads((DATA / f"{name}.schema.json").read_text()))
    errors = {f"{'/'.join(map(str, e.absolute_path))}: {e.message}" for e in validator.iter_errors(document)}
    assert errors <= allowed, errors


def mftp_path(uri: str) -> str:
    assert uri.startswith("mftp://"), uri
    return uri[len("mftp://"):]


def request_component_metadata(conn, sysid: int, timeout_s: float = 10.0):
    """REQUEST_MESSAGE(397), re-sent each second as a GCS does; the COMPONENT_METADATA that comes back."""
    for _attempt in range(int(timeout_s)):
        conn.mav.command_long_send(sysid, 1, 512, 0, 397, 0, 0, 0, 0, 0, 0)
        m = conn.recv_match(type="COMPONENT_METADATA", blocking=True, timeout=1.0)
        if m is not None:
            return m
    pytest.fail(f"no COMPONENT_METADATA within {timeout_s} s")


def mavftp_get(ftp: mavftp.MAVFTP, remote: str, local: Path) -> bytes:
    ret = ftp.cmd_get([remote, str(local)])
    assert ret.return_code == 0
    ret = ftp.process_ftp_reply("OpenFileRO", timeout=20)
    assert ret.return_code == 0, f"get {remote}: {ret.return_code}"
    return local.read_bytes()


def test_pymavlink_mavftp_downloads_the_metadata_its_uris_name(mavquad_vehicle, tmp_path, monkeypatch, caplog):
    v = mavquad_vehicle(5, speed=2.0)
    conn = mavutil.mavlink_connection(v.gcs_udpout, source_system=255, source_component=190)
    try:
        conn.mav.heartbeat_send(6, 8, 0, 0, 0)
        assert conn.wait_heartbeat(timeout=10) is not None
        # The pinned pymavlink dialects lack COMPONENT_METADATA: the client decodes it with the generated
        # class, put in the map its parser reads (mavutil switches to the MAVLink 2 dialect on the first frame).
        decode_map = type(conn.mav).decode.__globals__["mavlink_map"]
        monkeypatch.setitem(decode_map, 397, component_messages.MAVLink_component_metadata_message)
        av = None
        for _ in range(10):
            conn.mav.command_long_send(v.sysid, 1, 512, 0, 148, 0, 0, 0, 0, 0, 0)
            av = conn.recv_match(type="AUTOPILOT_VERSION", blocking=True, timeout=1.0)
            if av is not None:
                break
        assert av is not None and av.capabilities & mavutil.mavlink.MAV_PROTOCOL_CAPABILITY_FTP

        cm = request_component_metadata(conn, v.sysid)
        expected = metadata_for(PARAMS)
        assert cm.file_crc == expected.general_crc

        ftp = mavftp.MAVFTP(conn, v.sysid, 1)
        ftp.cmd_list(["etc/extras"])
        ftp.process_ftp_reply("ListDirectory", timeout=10)
        listed = {e.name: e.size_b for e in ftp.list_result}
        assert set(listed) == {"component_general.json.xz", "parameters.json.xz", "all_events.json.xz"}

        general_xz = mavftp_get(ftp, mftp_path(cm.uri), tmp_path / "general.json.xz")
        general_json = lzma.decompress(general_xz)
        assert px4_crc32(general_json) == cm.file_crc and len(general_xz) == listed["component_general.json.xz"]
        general = json.loads(general_json)
        validate(general, "general")
        (entry,) = [t for t in general["metadataTypes"] if t["type"] == 1]

        params_xz = mavftp_get(ftp, mftp_path(entry["uri"]), tmp_path / "parameters.json.xz")
        assert px4_crc32(params_xz) == entry["fileCrc"]
        params = json.loads(lzma.decompress(params_xz))
        validate(params, "parameter", allowed={"version: 1 is less than the minimum of 3"})   # QGC needs 1
        assert [p["name"] for p in params["parameters"]] == [p.name for p in PARAMS]

        with caplog.at_level(logging.INFO):
            ret = ftp.cmd_crc([mftp_path(entry["uri"])])
        assert ret.return_code == 0
        crcs = re.findall(r"crc: \S+ 0x([0-9a-f]{8})", caplog.text)
        assert crcs and int(crcs[-1], 16) == entry["fileCrc"]
    finally:
        conn.close()


def test_mavsdk_component_metadata_gets_the_parameter_descriptions(mavquad_vehicle):
    mavsdk = pytest.importorskip("mavsdk")
    v = mavquad_vehicle(6, speed=2.0)
    asyncio.run(asyncio.wait_for(_mavsdk_metadata(mavsdk, v), 120))


async def _mavsdk_metadata(mavsdk, v) -> None:
    from mavsdk import ComponentType
    from mavsdk.asyncio import Configuration, Mavsdk
    from mavsdk.asyncio.plugins.component_metadata import ComponentMetadataAsync, MetadataType

    cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(cfg) as m:
        await m.add_any_connection(f"udpin://127.0.0.1:{v.api_destination}")
        system = await m.first_autopilot(timeout_s=10.0)
        assert system is not None
        metadata = ComponentMetadataAsync(system)
        updates = metadata.subscribe_metadata_available()
        await metadata.request_autopilot_component()
        parameter_json = None

        async def wait_for_parameters():
            nonlocal parameter_json
            async for update in updates:
                if update.type == MetadataType.PARAMETER:
                    parameter_json = update.json_metadata
                if update.type == MetadataType.ALL_COMPLETED:
                    return

        try:
            await asyncio.wait_for(wait_for_parameters(), 60)
        finally:
            await updates.aclose()
        assert parameter_json, "MAVSDK reported no parameter metadata"
        params = {p["name"]: p for p in json.loads(parameter_json)["parameters"]}
        assert set(params) == {p.name for p in PARAMS}
        assert params["MPC_TILTMAX_AIR"]["units"] == "deg" and params["MPC_TILTMAX_AIR"]["max"] == 70


def test_mavproxy_ftp_module_gets_the_metadata_and_its_crcs_match(mavquad_vehicle, tmp_path):
    from test_mavproxy import MAVPROXY, MavproxySession
    if MAVPROXY is None:
        pytest.skip("MAVProxy is not installed (pip install -e '.[test]')")
    v = mavquad_vehicle(7, speed=2.0)
    mp = MavproxySession(v.gcs_port, v.sysid, tmp_path)
    try:
        mp.expect(f"Detected vehicle {v.sysid}:1", 15)
        mp.expect("parameters", 30)                   # its param fetch (FTP @PARAM/param.pck: FileNotFound, then the list)
        mp.send("ftp list etc/extras")
        size = len(metadata_for(PARAMS).files.file("etc/extras/parameters.json.xz"))
        mp.expect(re.compile(rf"parameters\.json\.xz\s+{size}\b"), 30)
        local = tmp_path / "parameters.json.xz"
        mp.send(f"ftp get etc/extras/parameters.json.xz {local}")
        wrote = mp.expect(re.compile(r"Wrote (\d+) bytes to .*parameters\.json\.xz"), 30)
        assert int(wrote.group(1)) == size
        # MAVProxy prints that line before it closes the file: wait (bounded) for the bytes to land
        for _ in range(100):
            if local.stat().st_size == size:
                break
            time.sleep(0.05)
        params = json.loads(lzma.decompress(local.read_bytes()))
        validate(params, "parameter", allowed={"version: 1 is less than the minimum of 3"})
        assert [p["name"] for p in params["parameters"]] == [p.name for p in PARAMS]
        # MAVProxy computes the local file's CRC as ArduPilot and PX4 do and asks the vehicle's CalcFileCRC32
        mp.send(f"ftp crccmp {local} etc/extras")
        match = mp.expect(re.compile(r"crccmp: (\d+) match, (\d+) differ, (\d+) missing, (\d+) errors"), 30)
        assert match.groups() == ("1", "0", "0", "0"), mp.tail()
    finally:
        mp.close()
