"""Telemetry encoders and the stream scheduler, without sockets."""

from __future__ import annotations

import math
from collections import Counter

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from gcs_bridge.mavlink import telemetry as tm
from vehicle.interface import FlightMode, LandedState

CTX = tm.TelemetryContext(sysid=1, home_lat_deg=47.397742, home_lon_deg=8.545594, home_alt_m=488.0)


def roundtrip(msg):
    """Pack with our ids, parse back with a separate parser: what a client sees."""
    frame = msg.pack(mavlink2.MAVLink(None, 1, 1))
    parser = mavlink2.MAVLink(None, 255, 190)
    parser.robust_parsing = True
    out = parser.parse_char(frame)
    assert out is not None and out.get_type() == msg.get_type()
    return out


def test_heartbeat_says_px4_quadrotor_with_mode_and_armed_bit(make_snapshot):
    hb = roundtrip(tm.encode_heartbeat(make_snapshot(armed=True, mode=FlightMode.OFFBOARD), CTX))
    assert hb.type == mavlink2.MAV_TYPE_QUADROTOR
    assert hb.autopilot == mavlink2.MAV_AUTOPILOT_PX4
    assert hb.base_mode & mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert hb.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.custom_mode == 6 << 16                       # PX4 OFFBOARD main mode
    assert hb.system_status == mavlink2.MAV_STATE_ACTIVE
    hb = roundtrip(tm.encode_heartbeat(make_snapshot(armed=False, mode=FlightMode.HOLD), CTX))
    assert not hb.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.custom_mode == (4 << 16) | (3 << 24)          # AUTO.LOITER
    assert hb.system_status == mavlink2.MAV_STATE_STANDBY
    assert FlightMode.from_custom_mode(hb.custom_mode) is FlightMode.HOLD


def test_heartbeat_golden_frame(make_snapshot):
    """Byte for byte, so an accidental change of ids, flags or CRC extra shows."""
    frame = tm.encode_heartbeat(make_snapshot(armed=True, mode=FlightMode.OFFBOARD), CTX).pack(mavlink2.MAVLink(None, 1, 1))
    # payload: custom_mode u32 LE, type, autopilot, base_mode, system_status, version
    assert frame[:10] == bytes([0xFD, 9, 0, 0, 0, 1, 1, 0, 0, 0])
    assert frame[10:19] == (6 << 16).to_bytes(4, "little") + bytes([2, 12, 0b1001_1101, 4, 3])
    assert len(frame) == 21


def test_time_fields_come_from_simulated_time(make_snapshot):
    snap = make_snapshot(time_s=12.3456)
    assert roundtrip(tm.encode_attitude(snap, CTX)).time_boot_ms == 12345
    assert roundtrip(tm.encode_gps_raw_int(snap, CTX)).time_usec == 12345600


def test_local_and_global_position_agree_flat_earth(make_snapshot):
    snap = make_snapshot(position_ned_m=(111.0, -50.0, -20.0), velocity_ned_mps=(1.0, -2.0, 0.5))
    lp = roundtrip(tm.encode_local_position_ned(snap, CTX))
    assert (lp.x, lp.y, lp.z) == pytest.approx((111.0, -50.0, -20.0))
    gp = roundtrip(tm.encode_global_position_int(snap, CTX))
    north, east = tm.ned_from_lat_lon(CTX, gp.lat / 1e7, gp.lon / 1e7)
    assert north == pytest.approx(111.0, abs=0.02) and east == pytest.approx(-50.0, abs=0.02)
    assert gp.lat > 473977420 and gp.lon < 85455940            # north and west of home
    assert gp.alt == 508000 and gp.relative_alt == 20000       # mm AMSL, mm above home
    assert (gp.vx, gp.vy, gp.vz) == (100, -200, 50)            # cm/s NED
    raw = roundtrip(tm.encode_gps_raw_int(snap, CTX))
    assert (raw.lat, raw.lon, raw.alt) == (gp.lat, gp.lon, gp.alt)
    assert raw.fix_type == mavlink2.GPS_FIX_TYPE_3D_FIX


def test_heading_is_wrapped_to_0_360(make_snapshot):
    gp = roundtrip(tm.encode_global_position_int(make_snapshot(yaw_rad=-math.pi / 2), CTX))
    assert gp.hdg == 27000
    assert roundtrip(tm.encode_vfr_hud(make_snapshot(yaw_rad=-math.pi / 2), CTX)).heading == 270


def test_sys_status_makes_mavsdk_health_all_ok_and_carries_comm_errors(make_snapshot):
    ctx = tm.TelemetryContext(comm=tm.CommStats.from_counts(errors=5, received=95))
    st = roundtrip(tm.encode_sys_status(make_snapshot(), ctx))
    for bit in (
        mavlink2.MAV_SYS_STATUS_SENSOR_3D_GYRO,
        mavlink2.MAV_SYS_STATUS_SENSOR_3D_ACCEL,
        mavlink2.MAV_SYS_STATUS_SENSOR_3D_MAG,
        mavlink2.MAV_SYS_STATUS_SENSOR_GPS,
        mavlink2.MAV_SYS_STATUS_PREARM_CHECK,
    ):
        assert st.onboard_control_sensors_present & bit
        assert st.onboard_control_sensors_enabled & bit
        assert st.onboard_control_sensors_health & bit
    assert st.errors_comm == 5 and st.drop_rate_comm == 500     # 5 % in centi-percent
    assert st.voltage_battery == 12600 and st.battery_remaining == 100


def test_landed_state_and_motor_outputs(make_snapshot):
    snap = make_snapshot(landed_state=LandedState.IN_AIR, motor_output=(0.0, 0.25, 0.5, 1.0))
    assert roundtrip(tm.encode_extended_sys_state(snap, CTX)).landed_state == mavlink2.MAV_LANDED_STATE_IN_AIR
    servo = roundtrip(tm.encode_servo_output_raw(snap, CTX))
    assert (servo.servo1_raw, servo.servo2_raw, servo.servo3_raw, servo.servo4_raw) == (1000, 1250, 1500, 2000)


def test_every_encoder_packs(make_snapshot):
    snap = make_snapshot(time_s=5000.0)  # time_usec beyond uint32 for SERVO_OUTPUT_RAW
    for name in tm.ENCODERS:
        assert roundtrip(tm.encode(name, snap, CTX)).get_type() == name


def test_message_cache_encodes_each_message_once_per_snapshot(make_snapshot):
    """The bridge and the zenoh mirror share one cache: the second sender of an
    instant gets the very message the first one sent; SYS_STATUS, which carries
    each sender's own comm stats, is encoded for every caller."""
    cache = tm.MessageCache(CTX)
    snap = make_snapshot(time_s=1.0)
    first = cache.encode("ATTITUDE", snap)
    assert cache.encode("ATTITUDE", snap) is first
    assert cache.encode("GLOBAL_POSITION_INT", snap).lat == tm.encode("GLOBAL_POSITION_INT", snap, CTX).lat
    later = make_snapshot(time_s=1.02)
    assert cache.encode("ATTITUDE", later) is not first
    assert cache.encode("ATTITUDE", later).time_boot_ms == 1020
    comm = tm.CommStats(errors_comm=7, drop_rate_comm=50)
    assert cache.encode("SYS_STATUS", later, comm).errors_comm == 7
    assert cache.encode("SYS_STATUS", later).errors_comm == 0      # not the other caller's figure


def test_a_node_refuses_a_cache_built_on_another_context():
    from gcs_bridge.mavlink.node import MavlinkNode
    from vehicle.sim import Vehicle

    other = tm.MessageCache(tm.TelemetryContext(sysid=2))
    with pytest.raises(ValueError, match="TelemetryContext"):
        MavlinkNode(Vehicle(), CTX, {"api": tm.ONBOARD_RATES_HZ}, messages=other)
    shared = tm.MessageCache(CTX)
    assert MavlinkNode(Vehicle(), CTX, {"api": tm.ONBOARD_RATES_HZ}, messages=shared).messages is shared


def count_due(sched, t_end_s, dt_s=0.001):
    counts = Counter()
    for i in range(int(round(t_end_s / dt_s)) + 1):
        now = i * dt_s
        d = sched.deadline()
        if d is not None and now >= d:
            counts.update(sched.due(now))
    return counts


def test_scheduler_keeps_nominal_rates_on_absolute_slots():
    sched = tm.StreamScheduler({"HEARTBEAT": 1.0, "ATTITUDE": 50.0, "LOCAL_POSITION_NED": 30.0})
    counts = count_due(sched, 10.0)
    assert counts == {"HEARTBEAT": 11, "ATTITUDE": 501, "LOCAL_POSITION_NED": 301}


def test_scheduler_sends_once_after_a_stall_and_stays_on_grid():
    sched = tm.StreamScheduler({"ATTITUDE": 10.0})
    assert sched.due(0.0) == ["ATTITUDE"]
    assert sched.deadline() == pytest.approx(0.1)
    assert sched.due(0.55) == ["ATTITUDE"]          # five slots missed: one message
    assert sched.deadline() == pytest.approx(0.6)   # next slot on the grid, not 0.65
    assert sched.due(0.59) == []


def test_set_interval_semantics():
    sched = tm.StreamScheduler(tm.GCS_RATES_HZ)
    assert sched.set_interval("ATTITUDE", 40.0, now_s=1.01)
    assert sched.rate_hz("ATTITUDE") == 40.0 and sched.interval_us(mavlink2.MAVLINK_MSG_ID_ATTITUDE) == 25000
    assert "ATTITUDE" not in sched.due(1.02)
    assert "ATTITUDE" in sched.due(1.025)                  # first slot of the 40 Hz grid after 1.01 s
    assert sched.set_interval(mavlink2.MAVLINK_MSG_ID_ATTITUDE, -1)
    assert sched.rate_hz("ATTITUDE") == 0.0 and sched.interval_us("ATTITUDE") == -1
    assert sched.set_interval("ATTITUDE", 0)               # back to this link's default
    assert sched.rate_hz("ATTITUDE") == tm.GCS_RATES_HZ["ATTITUDE"]
    assert sched.set_interval("ACTUATOR_OUTPUT_STATUS", 0)  # no default: stays off
    assert sched.rate_hz("ACTUATOR_OUTPUT_STATUS") == 0.0
    assert sched.set_interval("ACTUATOR_OUTPUT_STATUS", 5.0)
    assert sched.set_interval("ATTITUDE", 1e6) and sched.rate_hz("ATTITUDE") == tm.MAX_RATE_HZ
    assert not sched.set_interval(mavlink2.MAVLINK_MSG_ID_HIGHRES_IMU, 10.0)  # not encodable
    assert sched.interval_us(mavlink2.MAVLINK_MSG_ID_HIGHRES_IMU) == 0
    assert not sched.set_interval("ATTITUDE", math.nan)


def test_deadline_follows_every_change_of_the_schedule():
    sched = tm.StreamScheduler({"ATTITUDE": 10.0})
    assert sched.deadline() == 0.0 and sched.deadline() == 0.0     # asked twice, nothing changed
    sched.due(0.0)
    assert sched.deadline() == pytest.approx(0.1)
    assert sched.set_interval("ATTITUDE", 40.0, now_s=0.01)
    assert sched.deadline() == pytest.approx(0.025)
    assert sched.set_interval("ATTITUDE", -1)
    assert sched.deadline() is None
    assert sched.set_interval("ATTITUDE", 0, now_s=0.31)              # default again, next slot on its grid
    assert sched.deadline() == pytest.approx(0.4)


def test_disabled_everything_has_no_deadline():
    sched = tm.StreamScheduler({"HEARTBEAT": 1.0})
    sched.set_interval("HEARTBEAT", -1)
    assert sched.deadline() is None and sched.due(100.0) == []


def test_api_link_defaults_meet_client_needs():
    assert tm.ONBOARD_RATES_HZ["ATTITUDE"] >= 20 and tm.ONBOARD_RATES_HZ["LOCAL_POSITION_NED"] >= 20
    for table in (tm.GCS_RATES_HZ, tm.ONBOARD_RATES_HZ):
        assert table["HEARTBEAT"] == 1.0 and table["HOME_POSITION"] >= 0.5


def test_rate_cap_caps_defaults_current_and_requested_rates():
    s = tm.StreamScheduler(tm.ONBOARD_RATES_HZ)
    s.cap_rates(5.0, now_s=1.0)
    assert max(s.rates().values()) == 5.0 and s.rate_hz("BATTERY_STATUS") == 0.5
    assert s.set_interval("ATTITUDE", 100.0, now_s=1.0) and s.rate_hz("ATTITUDE") == 5.0
    assert s.set_interval("ATTITUDE", 0.0) and s.rate_hz("ATTITUDE") == 5.0        # the default, capped
    assert s.set_interval("ATTITUDE", -1.0) and s.rate_hz("ATTITUDE") == 0.0       # off still works
    for bad in (0.0, -1.0, 251.0, math.nan):
        with pytest.raises(ValueError):
            s.cap_rates(bad)


def test_a_capped_node_sends_no_stream_faster_than_the_cap(make_snapshot):
    from gcs_bridge.mavlink.node import MavlinkNode
    from vehicle.params import ParameterStore

    class Still:
        params = ParameterStore()

        def snapshot(self):
            return snap

    snap = make_snapshot()
    node = MavlinkNode(Still(), CTX, {"gcs": tm.GCS_RATES_HZ, "api": tm.ONBOARD_RATES_HZ})
    node.cap_stream_rates(2.0)
    sent = Counter()
    for k in range(10001):                  # 10 s of simulated time in 1 ms steps
        now = k / 1000
        deadline = node.deadline()
        if deadline is not None and deadline <= now + 1e-12:
            for out in node.on_timer(now, snap):
                if out.to is not None:              # (EVERYONE: the events, not a stream)
                    sent[(out.to.link, out.message.get_type())] += 1
    assert sent[("api", "ATTITUDE")] == sent[("gcs", "ATTITUDE")] == 21   # slots 0, 0.5, ..., 10 s
    assert max(sent.values()) == 21 and sent[("api", "BATTERY_STATUS")] == 6   # 0.5 Hz is under the cap
