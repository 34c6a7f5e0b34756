"""Zenoh JSON commands -> vehicle Commands, and telemetry payloads (sans-I/O: no
session, no vehicle; the mirror's core is in test_zenoh_core.py, the end-to-end
tests with real sessions are in test_zenoh_mirror.py)."""

from __future__ import annotations

import json
import math

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from gcs_bridge.mavlink import telemetry
from gcs_bridge.zenoh.commands import ParsedCommand, Rejection, parse_command, request_id_of
from gcs_bridge.zenoh.keys import VehicleIdentity
from gcs_bridge.zenoh.payloads import dumps, event_payload, message_json, message_payload, status_payload
from gcs_bridge.zenoh.session import ZenohOptions, ZenohOptionsError, options_from_args
from gcs_bridge.zenoh.streams import STREAMS, zenoh_rates_hz
from vehicle.interface import (
    Arm,
    Disarm,
    Event,
    FlightMode,
    Land,
    ReturnToLaunch,
    Setpoint,
    SetpointCommand,
    SetpointFrame,
    SetMode,
    Severity,
    Takeoff,
)


def ok(name: str, payload: bytes | str) -> ParsedCommand:
    result = parse_command(name, payload.encode() if isinstance(payload, str) else payload)
    assert isinstance(result, ParsedCommand), result
    return result


def rejected(name: str, payload: bytes | str) -> str:
    result = parse_command(name, payload.encode() if isinstance(payload, str) else payload)
    assert isinstance(result, Rejection), result
    return result.reason


# ---- velocity ------------------------------------------------------------------


def test_velocity_is_ned_metres_per_second_with_yaw_in_radians():
    cmd = ok("velocity", '{"vx": 1.5, "vy": -0.5, "vz": -1, "yaw": 1.57}').command
    assert cmd == SetpointCommand(Setpoint(
        frame=SetpointFrame.LOCAL_NED, velocity_mps=(1.5, -0.5, -1.0), yaw_rad=1.57,
    ))


def test_velocity_axes_left_out_are_not_commanded_and_body_frame_maps_to_body_ned():
    sp = ok("velocity", '{"vx": 2, "frame": "body", "yaw_rate": 0.3}').command.setpoint
    assert sp.frame == SetpointFrame.BODY_NED
    assert sp.velocity_mps == (2.0, None, None)
    assert sp.yaw_rate_radps == 0.3 and sp.yaw_rad is None


@pytest.mark.parametrize("payload, words", [
    ('{"vx": NaN}', "NaN"),
    ('{"vx": Infinity}', "Infinity"),
    ('{"vy": -Infinity}', "-Infinity"),
    ('{"vx": "fast"}', "'vx' must be a number"),
    ('{"vx": true}', "'vx' must be a number"),
    ('{"vx": [1]}', "'vx' must be a number"),
    ('{"yaw": 1}', "at least one of"),
    ('{}', "at least one of"),
    ('{"vx": 1, "vn": 2}', "unknown key(s) 'vn'"),
    ('{"vx": 1, "frame": "world"}', "'frame' must be one of"),
    ('{"vx": 1' + "0" * 400 + "}", "out of any sensible range"),
    ('{"vx": 1e400}', "'vx' must be a finite number"),
    ("[1, 2, 3]", "must be a JSON object"),
    ('"vx"', "must be a JSON object"),
    ("{bad json", "invalid JSON"),
    (b"\xff\xfe", "not UTF-8"),
    ("[" * 100000 + "]" * 100000, "larger than"),
])
def test_malformed_velocity_is_rejected_with_a_reason(payload, words):
    assert words in rejected("velocity", payload)


def test_out_of_range_speeds_are_well_formed_the_vehicle_decides_the_limits():
    # Limits live in the vehicle (one rule for MAVLink and zenoh): parsing passes them on.
    assert ok("velocity", '{"vx": 100}').command.setpoint.velocity_mps == (100.0, None, None)


# ---- the other commands --------------------------------------------------------


def test_arm_disarm_force():
    assert ok("arm", '{"arm": true}').command == Arm(force=False)
    assert ok("arm", '{"arm": false, "force": true}').command == Disarm(force=True)
    assert "needs 'arm'" in rejected("arm", "{}")
    assert "true or false" in rejected("arm", '{"arm": 1}')
    assert "true or false" in rejected("arm", '{"arm": true, "force": "yes"}')


def test_mode_names_are_flight_mode_names_in_any_case():
    assert ok("mode", '{"mode": "offboard"}').command == SetMode(FlightMode.OFFBOARD)
    assert ok("mode", '{"mode": " HOLD "}').command == SetMode(FlightMode.HOLD)
    reason = rejected("mode", '{"mode": "ACRO"}')
    assert "unknown mode 'ACRO'" in reason and "OFFBOARD" in reason
    assert "must be a string" in rejected("mode", '{"mode": 6}')


def test_takeoff_land_rtl_accept_an_empty_payload():
    assert ok("takeoff", b"").command == Takeoff(None)
    assert ok("takeoff", '{"altitude": 5}').command == Takeoff(5.0)
    assert "finite" in rejected("takeoff", '{"altitude": 1e999}')
    assert ok("land", b"").command == Land()
    assert ok("land", "{}").command == Land()
    assert ok("rtl", " ").command == ReturnToLaunch()
    assert "unknown key(s) 'now'" in rejected("land", '{"now": true}')


def test_unknown_command_and_request_ids():
    assert "unknown command 'flip'" in rejected("flip", "{}")
    assert ok("land", '{"id": "abc"}').request_id == "abc"
    assert ok("arm", '{"arm": true, "id": 42}').request_id == 42
    assert "'id' must be" in rejected("land", '{"id": [1]}')
    # a rejected payload still gives its id back when it has one
    assert request_id_of(b'{"id": 9, "vx": NaN}') == 9
    assert request_id_of(b"{bad") is None


# ---- telemetry payloads --------------------------------------------------------


def test_payload_numbers_are_what_a_mavlink_receiver_decodes(make_snapshot):
    snap = make_snapshot(time_s=12.345, roll_rad=0.1, pitch_rad=-0.2, yaw_rad=1.1, omega_frd_radps=(0.01, 0.02, 0.03),
                         q_wxyz=(0.9, 0.1, 0.2, 0.3))
    ctx = telemetry.TelemetryContext()
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    for key, stream in STREAMS.items():
        msg = telemetry.ENCODERS[stream.message](snap, ctx)
        payload = json.loads(dumps(stream.build(msg, snap)))     # what a subscriber gets
        decoded = mav.decode(bytearray(msg.pack(mav))).to_dict()
        del decoded["mavpackettype"]
        for field, value in decoded.items():
            if key == "motors" and field == "actuator":
                assert payload[field] == value[:4]
            else:
                assert payload[field] == value and type(payload[field]) is type(value), (key, field)
        assert payload["time_boot_ms"] == 12345


def test_every_encoded_message_and_a_text_decode_the_same_as_in_pymavlink(make_snapshot):
    """message_payload must agree with a receiver for every message we can encode,
    including arrays (BATTERY_STATUS's cell voltages) and char[] (STATUSTEXT)."""
    snap = make_snapshot(time_s=3.21, roll_rad=0.3, yaw_rad=-2.0, position_ned_m=(1.5, -2.25, -3.125))
    ctx = telemetry.TelemetryContext()
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    text = mavlink2.MAVLink_statustext_message(4, b"Takeoff detected", 0, 0)
    msgs = [encode(snap, ctx) for encode in telemetry.ENCODERS.values()] + [text]
    for msg in msgs:
        decoded = mav.decode(bytearray(msg.pack(mav))).to_dict()
        del decoded["mavpackettype"]
        payload = message_payload(msg, 3210)
        assert list(payload)[: len(decoded)] == list(decoded), msg.get_type()   # same fields, same order
        for field, value in decoded.items():
            assert payload[field] == value and type(payload[field]) is type(value), (msg.get_type(), field)
        # the JSON carries exactly those values and types, in pymavlink's field order
        from_json = json.loads(message_json(msg, 3210))
        assert from_json == payload and list(from_json) == list(payload), msg.get_type()
        assert all(type(from_json[f]) is type(v) for f, v in payload.items()), msg.get_type()


def test_a_nan_or_inf_field_is_published_as_null():
    """JSON has no NaN or Inf: the encoder writes null, inside arrays too."""
    nan_roll = mavlink2.MAVLink_attitude_message(100, math.nan, 0.5, 1.0, 0.0, 0.0, 0.0)
    inf_q = mavlink2.MAVLink_attitude_quaternion_message(100, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
                                                         (0.0, math.inf, 0.0, 0.0))
    assert json.loads(message_json(nan_roll, 100)) == {
        "time_boot_ms": 100, "roll": None, "pitch": 0.5, "yaw": 1.0, "rollspeed": 0.0, "pitchspeed": 0.0, "yawspeed": 0.0}
    assert json.loads(message_json(inf_q, 100))["repr_offset_q"] == [0.0, None, 0.0, 0.0]


def test_heartbeat_says_armed_mode_and_landed_state_in_words(make_snapshot):
    snap = make_snapshot(armed=True, mode=FlightMode.OFFBOARD)
    msg = telemetry.encode_heartbeat(snap, telemetry.TelemetryContext())
    payload = json.loads(dumps(STREAMS["heartbeat"].build(msg, snap)))
    assert payload["armed"] is True and payload["mode"] == "OFFBOARD" and payload["landed_state"] == "ON_GROUND"
    assert payload["custom_mode"] == FlightMode.OFFBOARD.px4_custom_mode


def test_an_event_keeps_its_whole_text_and_says_its_severity():
    text = "Failsafe: offboard setpoints lost for 0.5 s, switching to HOLD (" + "x" * 60 + ")"
    payload = event_payload(Event(12.3456, Severity.WARNING, text))
    assert payload == {"severity": 4, "severity_name": "WARNING", "text": text, "time_boot_ms": 12345}
    assert json.loads(dumps(payload)) == payload


def test_status_is_json_even_with_nan_and_carries_counters(make_snapshot):
    snap = make_snapshot(thrust_n=math.nan)
    identity = VehicleIdentity.of_instance(256)
    doc = json.loads(dumps(status_payload(snap, identity, {"published": 5})))
    assert (doc["vehicle_id"], doc["sysid"], doc["network"]) == (257, 3, 1)
    assert doc["motors"]["thrust_n"] is None
    assert doc["counters"]["zenoh"] == {"published": 5} and doc["setpoint"] is None


def test_zenoh_rates_follow_the_api_link():
    rates = zenoh_rates_hz()
    assert rates["attitude"] == telemetry.ONBOARD_RATES_HZ["ATTITUDE"]
    assert rates["local_position_ned"] == telemetry.ONBOARD_RATES_HZ["LOCAL_POSITION_NED"]
    assert rates["motors"] == telemetry.ONBOARD_RATES_HZ["SERVO_OUTPUT_RAW"]
    assert set(rates) == set(STREAMS)


# ---- session options -------------------------------------------------------------


class Args:
    def __init__(self, **kw):
        self.__dict__.update(kw)


def test_default_is_a_loopback_peer_on_7447_plus_instance():
    opts = options_from_args(Args(instance=3))
    assert opts == ZenohOptions(mode="peer", listen=("tcp/127.0.0.1:7450",), connect=(), prefix="mavquad")
    assert options_from_args(Args(no_zenoh=True)) is None


def test_client_defaults_to_the_mavquad_router_and_cannot_listen():
    opts = options_from_args(Args(zenoh_mode="client"))
    assert opts.connect == ("tcp/127.0.0.1:7446",) and opts.listen == ()
    with pytest.raises(ZenohOptionsError, match="does not listen"):
        options_from_args(Args(zenoh_mode="client", zenoh_listen=["tcp/127.0.0.1:9000"]))


@pytest.mark.parametrize("prefix", ["", "a/*", "/a", "a/", "a//b", "a$b"])
def test_bad_prefixes_are_refused(prefix):
    with pytest.raises(ZenohOptionsError, match="--zenoh-prefix"):
        options_from_args(Args(zenoh_prefix=prefix))


def test_multicast_scouting_is_off_in_every_config():
    from gcs_bridge.zenoh.session import session_config

    for opts in (ZenohOptions(listen=("tcp/127.0.0.1:1",)), ZenohOptions(mode="client", connect=("tcp/127.0.0.1:1",))):
        assert json.loads(session_config(opts).get_json("scouting/multicast/enabled")) is False
