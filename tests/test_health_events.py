"""PX4's events protocol and its health and arming checks report, sans I/O.

The sender's sequence, 1 Hz CURRENT_EVENT_SEQUENCE (RESET while empty, as
PX4), REQUEST_EVENT from the bounded buffer and RESPONSE_EVENT_ERROR for what
it no longer holds; the report's events decoded back with the served metadata
(libevents' format, validated with libevents' schema; the summary ids are
libevents' own test ids); reporting on change only, rate limited as PX4's
Report; the vehicle's structured failures, alone and in a swarm.
"""

from __future__ import annotations

import json
import lzma
import struct
from pathlib import Path

import jsonschema
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from gcs_bridge.mavlink import component_messages as ev
from gcs_bridge.mavlink.component_metadata import EVENTS_PATH, metadata_for
from gcs_bridge.mavlink.events import EventSender, decode_unknown
from gcs_bridge.mavlink.health_events import (
    MIN_REPORT_INTERVAL_S,
    NAV_STATE,
    HealthReporter,
    encode_report,
    event_id,
    events_metadata,
)
from gcs_bridge.mavlink.node import MavlinkNode, OnLink, Peer
from gcs_bridge.mavlink.outbox import EVERYONE
from gcs_bridge.mavlink.telemetry import GCS_RATES_HZ, ONBOARD_RATES_HZ, TelemetryContext
from vehicle.fleet import Fleet
from vehicle.health_checks import ALL_MODES, Check, CheckFailure, HealthComponent, can_arm, can_run
from vehicle.interface import FailureType, FailureUnit, FlightMode, Health, InjectFailure
from vehicle.params import ParameterStore
from vehicle.prearm import POSITION_MODES
from vehicle.sim import Vehicle

SCHEMA = Path(__file__).parent / "data" / "component_metadata" / "events.schema.json"
GPS_OFF = InjectFailure(FailureUnit.SENSOR_GPS, FailureType.OFF)
GPS_OK = InjectFailure(FailureUnit.SENSOR_GPS, FailureType.OK)
_client = ev.MAVLink(None, 255, 190)


def request(first: int, last: int, sysid: int = 1, compid: int = 1):
    """A REQUEST_EVENT as the vehicle gets it: packed by a client, parsed back by the events' dialect."""
    frame = ev.MAVLink_request_event_message(sysid, compid, first, last).pack(_client)
    return ev.MAVLink(None, 0, 0).decode(bytearray(frame))


# ---- the sequence, the buffer, REQUEST_EVENT ------------------------------------------------------


def test_sequences_count_from_zero_and_wrap_at_16_bits():
    s = EventSender(1, 1)
    assert [s.emit(7, 0x66, b"", 0.0).sequence for _ in range(3)] == [0, 1, 2]
    s._latest = 0xFFFE
    assert [s.emit(7, 0x66, b"", 0.0).sequence for _ in range(3)] == [0xFFFF, 0, 1]
    with pytest.raises(ValueError, match="40"):
        s.emit(7, 0x66, bytes(41), 0.0)                    # our own misuse raises


def test_current_sequence_at_1hz_with_reset_until_the_first_event():
    s = EventSender(1, 1)
    assert s.deadline() == 0.0
    (first,) = s.on_timer(0.0)
    assert first.get_type() == "CURRENT_EVENT_SEQUENCE" and first.flags == ev.MAV_EVENT_CURRENT_SEQUENCE_FLAGS_RESET
    assert s.on_timer(0.5) == [] and s.deadline() == 1.0
    s.emit(9, 0x66, b"\x01", 0.7)
    (second,) = s.on_timer(1.0)
    assert second.sequence == 0 and second.flags == 0
    times = [t / 10 for t in range(10, 60)]
    assert sum(len(s.on_timer(t)) for t in times) == 4      # 2, 3, 4, 5 s


def test_request_event_resends_what_is_held_and_errors_for_what_is_gone():
    s = EventSender(1, 1, buffer_events=4)
    sent = [s.emit(100 + i, 0x66, bytes([i]), i * 0.1) for i in range(6)]     # 0..5; 0 and 1 dropped
    again = s.handle(request(2, 5), 1.0)
    assert [m.get_type() for m in again] == ["EVENT"] * 4
    assert [m.pack(_client)[10:] for m in again] == [m.pack(_client)[10:] for m in sent[2:]]   # byte for byte
    (gone,) = s.handle(request(0, 0), 1.0)
    assert gone.get_type() == "RESPONSE_EVENT_ERROR" and gone.reason == ev.MAV_EVENT_ERROR_REASON_UNAVAILABLE
    assert (gone.sequence, gone.sequence_oldest_available) == (0, 2)
    assert (gone.target_system, gone.target_component) == (255, 190)       # to the one who asked
    assert s.counters.resent == 4 and s.counters.unavailable == 1
    assert s.handle(request(2, 2, sysid=9), 1.0) == []                       # for another vehicle


def test_a_request_across_the_wrap_and_a_huge_range_stay_bounded():
    s = EventSender(1, 1, buffer_events=3)
    s._latest = 0xFFFD
    for _ in range(4):                                                       # 0xFFFE, 0xFFFF, 0, 1; 0xFFFE dropped
        s.emit(5, 0x66, b"", 0.0)
    assert [m.sequence for m in s.handle(request(0xFFFF, 1), 0.0)] == [0xFFFF, 0, 1]   # across the wrap
    (gone,) = s.handle(request(0xFFFE, 0xFFFE), 0.0)
    assert gone.get_type() == "RESPONSE_EVENT_ERROR" and gone.sequence_oldest_available == 0xFFFF
    huge = s.handle(request(1, 0), 0.0)                                      # all 65536: clamped to the buffer
    assert len(huge) == 3 and s.counters.clamped_requests == 1


def test_the_node_decodes_request_event_the_common_dialect_does_not_know():
    node = MavlinkNode(_Still(), TelemetryContext(sysid=1), {"gcs": GCS_RATES_HZ, "api": ONBOARD_RATES_HZ})
    node.on_timer(0.0, _Still().snapshot())                                 # the first report: 2 events
    frame = ev.MAVLink_request_event_message(1, 1, 0, 2).pack(_client)
    unknown = mavlink2.MAVLink(None, 0, 0).parse_char(frame)
    assert unknown.get_type() == "UNKNOWN_412"
    out = node.handle(unknown, 1.0, Peer("gcs", ("127.0.0.1", 14550)))
    assert [o.message.get_type() for o in out] == ["EVENT", "EVENT", "RESPONSE_EVENT_ERROR"]
    assert {o.to for o in out} == {OnLink("gcs")}
    corrupt = bytearray(frame)
    corrupt[-1] ^= 0xFF                                                      # bad CRC: counted, not answered
    bad = mavlink2.MAVLink(None, 0, 0)
    bad.robust_parsing = True
    msg = bad.parse_char(bytes(corrupt))
    assert decode_unknown(msg) is None
    assert node.handle(msg, 1.0, Peer("gcs", ("127.0.0.1", 14550))) == [] and node.counters.unknown_messages == 1


# ---- the report's encoding, read back with the metadata -------------------------------------------

_BASE = {"uint8_t": "B", "int8_t": "b", "uint16_t": "H", "int16_t": "h", "uint32_t": "I", "int32_t": "i",
         "uint64_t": "Q", "int64_t": "q", "float": "f"}


def decode(metadata: dict, msg) -> tuple[str, str, dict]:
    """An EVENT read the way libevents' parser reads it: its id's definition, arguments by type."""
    comp = metadata["components"][str(msg.id >> 24)]
    for group, body in comp["event_groups"].items():
        if (definition := body["events"].get(str(msg.id & 0xFFFFFF))) is not None:
            break
    else:
        raise AssertionError(f"no definition for {msg.id:#x}")
    fmt = "<" + "".join(_BASE.get(a["type"]) or _BASE[comp["enums"][a["type"]]["type"]]
                        for a in definition.get("arguments", []))
    values = struct.unpack_from(fmt, bytes(msg.arguments))
    return group, definition["name"], {a["name"]: v for a, v in zip(definition.get("arguments", []), values)}


def bits_of(metadata: dict, enum: str, names) -> int:
    entries = metadata["components"]["1"]["enums"][enum]["entries"]
    return sum(int(value) for value, e in entries.items() if e["name"] in names)


def test_the_metadata_validates_with_libevents_schema_and_is_what_ftp_serves():
    doc = events_metadata()
    assert list(jsonschema.Draft7Validator(json.loads(SCHEMA.read_text())).iter_errors(doc)) == []
    assert json.loads(lzma.decompress(metadata_for().files.file(EVENTS_PATH))) == json.loads(json.dumps(doc))
    names = {e["name"] for g in doc["components"]["1"]["event_groups"].values() for e in g["events"].values()}
    assert names == {c.spec.event_name for c in Check} | {"commander_arming_check_summary", "commander_health_summary"}
    groups = doc["components"]["1"]["navigation_mode_groups"]["groups"]
    assert groups[str(NAV_STATE[FlightMode.HOLD][0])] == [FlightMode.HOLD.px4_custom_mode]   # nav_state 4: loiter


def test_event_ids_are_px4s_hash_of_the_name():
    # libevents' own tests (libs/python/tests/health_and_arming_checks.py) use these sub ids
    assert event_id("commander_arming_check_summary") == (1 << 24) | 11047904
    assert event_id("commander_health_summary") == (1 << 24) | 1914663
    assert event_id("check_modes_global_pos") == (1 << 24) | 10011251


def test_a_gps_failure_reads_back_as_px4s_summary_check_and_health_events():
    doc = events_metadata()
    failures = (CheckFailure(Check.GLOBAL_POSITION, POSITION_MODES, "GPS lost"),)
    sender = EventSender(1, 1)
    msgs = [sender.emit(e.id, e.log_levels, e.arguments, 1.0) for e in encode_report(failures, Health(gps_ok=False))]
    decoded = [decode(doc, m) for m in msgs]
    assert [(g, n) for g, n, _ in decoded] == [("arming_check", "commander_arming_check_summary"),
                                              ("arming_check", "check_modes_global_pos"),
                                              ("health", "commander_health_summary")]
    summary, check, health = (args for _, _, args in decoded)
    position = {NAV_STATE[m][1] for m in POSITION_MODES}
    everything = {name for _, name, _ in NAV_STATE.values()}
    assert summary["can_arm"] == bits_of(doc, "navigation_mode_group_t", everything - position)   # ALTCTL only
    assert summary["can_run"] == summary["can_arm"]                        # a mode requirement: cannot run either
    assert summary["error"] == bits_of(doc, "health_component_t", {"system"}) and summary["warning"] == 0
    assert check == {"modes": bits_of(doc, "navigation_mode_group_t", position),
                     "health_component_index": HealthComponent.SYSTEM.value}
    assert msgs[1].log_levels == 0x33                                       # Error, internal and external
    assert msgs[0].log_levels == msgs[2].log_levels == 0x88                 # Protocol
    assert health["is_present"] == bits_of(doc, "health_component_t", {"gps", "battery", "motors_escs", "system"})
    assert health["error"] == bits_of(doc, "health_component_t", {"gps"}) and health["warning"] == 0
    assert [m.sequence for m in msgs] == [0, 1, 2]


def test_a_healthy_vehicle_reports_every_mode_armable():
    doc = events_metadata()
    sender = EventSender(1, 1)
    summary, health = (decode(doc, sender.emit(e.id, e.log_levels, e.arguments, 0.0))[2]
                       for e in encode_report((), Health()))
    every = bits_of(doc, "navigation_mode_group_t", {name for _, name, _ in NAV_STATE.values()})
    assert summary["can_arm"] == summary["can_run"] == every and summary["error"] == 0 and health["error"] == 0


# ---- reporting on change -----------------------------------------------------------------------------


def test_a_report_goes_out_on_change_rate_limited_and_on_request():
    r = HealthReporter(EventSender(1, 1))
    low = (CheckFailure(Check.BATTERY_LOW, ALL_MODES, "low battery"),)
    assert len(r.update((), Health(), 0.0)) == 2                 # the first report
    assert r.update((), Health(), 0.5) == [] and r.deadline() is None   # nothing changed: nothing sent
    assert r.update(low, Health(), 1.0) == []                     # changed inside PX4's 2 s: held back
    assert r.deadline() == MIN_REPORT_INTERVAL_S
    assert [m.get_type() for m in r.update(low, Health(), 2.0)] == ["EVENT"] * 3
    assert r.update(low, Health(), 10.0) == []
    r.request()                                                   # MAV_CMD_RUN_PREARM_CHECKS
    assert r.deadline() == 0.0 and len(r.update(low, Health(), 10.1)) == 3
    assert r.reports == 3


def test_run_prearm_checks_is_acked_and_resends_the_report():
    node = MavlinkNode(_Still(), TelemetryContext(sysid=1), {"gcs": GCS_RATES_HZ})
    snap = _Still().snapshot()
    assert _events(node.on_timer(0.0, snap)) == 2
    assert _events(node.on_timer(0.5, snap)) == 0
    cmd = mavlink2.MAVLink_command_long_message(1, 1, mavlink2.MAV_CMD_RUN_PREARM_CHECKS, 0, 0, 0, 0, 0, 0, 0, 0)
    frame = cmd.pack(mavlink2.MAVLink(None, 255, 190))
    (ack,) = node.handle(mavlink2.MAVLink(None, 0, 0).parse_char(frame), 0.6, Peer("gcs", ("127.0.0.1", 14550)))
    assert ack.message.get_type() == "COMMAND_ACK" and ack.message.result == mavlink2.MAV_RESULT_ACCEPTED
    out = node.on_timer(0.6, snap)
    assert _events(out) == 2 and all(o.to is EVERYONE for o in out if o.message.get_type() == "EVENT")


def _events(out) -> int:
    return sum(o.message.get_type() == "EVENT" for o in out)


class _Still:
    params = ParameterStore()

    def __init__(self) -> None:
        self._snap = Vehicle().snapshot()

    def snapshot(self):
        return self._snap


# ---- the vehicle's structured failures ------------------------------------------------------------------


def test_gps_lost_fails_px4s_two_checks_and_position_modes_cannot_run():
    v = Vehicle(params=ParameterStore({"SYS_FAILURE_EN": 1, "COM_ARM_WO_GPS": 0}))
    v.run_for(0.05)
    assert v.snapshot().checks == ()
    v.submit(GPS_OFF)
    v.run_for(0.05)
    checks = v.snapshot().checks
    assert [f.check for f in checks] == [Check.GPS_FIX, Check.GLOBAL_POSITION]
    assert checks[0].modes == ALL_MODES and checks[1].modes == POSITION_MODES
    assert not can_arm(checks, FlightMode.ALTCTL) and can_run(checks, FlightMode.ALTCTL)
    assert not can_run(checks, FlightMode.HOLD)
    v.submit(GPS_OK)
    v.run_for(0.05)
    assert v.snapshot().checks == ()


def test_a_swarm_reports_each_vehicles_own_checks_and_sends_nothing_while_they_stay():
    fleet = Fleet(3, params=[ParameterStore({"SYS_FAILURE_EN": 1}) for _ in range(3)])
    fleet.vehicle(1).submit(GPS_OFF)
    fleet.run_for(0.1)
    checks = [fleet.vehicle(k).snapshot().checks for k in range(3)]
    assert checks[0] == checks[2] == () and [f.check for f in checks[1]] == [Check.GLOBAL_POSITION]
    reporters = [HealthReporter(EventSender(1 + k, 1)) for k in range(3)]
    for t in range(0, 50):                                       # 5 s of 10 Hz checks
        for k, r in enumerate(reporters):
            snap = fleet.vehicle(k).snapshot()
            r.update(snap.checks, snap.health, t / 10)
    assert [r.reports for r in reporters] == [1, 1, 1]
    assert [r.sender.latest_sequence for r in reporters] == [1, 2, 1]   # 2 events, 3 with the failing check


def test_signed_event_frames_keep_a_valid_crc():
    """Signing re-CRCs each frame with its message's CRC extra: the events' come from the generated dialect."""
    from gcs_bridge.mavlink.signing import Signing

    key = bytes(range(32))
    msg = EventSender(1, 1).emit(event_id("check_battery_low"), 0x22, struct.pack("<IB", 7, 11), 1.0)
    unsigned = msg.pack(ev.MAVLink(None, 1, 1))
    signed = Signing(key, wall_clock=lambda: 1.7e9).sign_frames(unsigned, link_id=1)
    reader = ev.MAVLink(None, 0, 0)
    reader.signing.secret_key = key
    back = reader.decode(bytearray(signed))                              # raises on a bad CRC or signature
    assert back.get_type() == "EVENT" and back.id == msg.id and back.get_signed()
