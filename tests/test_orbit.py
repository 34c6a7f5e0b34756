"""DO_ORBIT as PX4's FlightTaskOrbit flies it, the same law for one vehicle and a
swarm, and the Fly-view commands' readings of DO_ORBIT / DO_SET_HOME /
PROTOCOL_VERSION without sockets."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2
from pymavlink.generator.mavcrc import x25crc

from gcs_bridge.mavlink.commands import CommandArgs
from gcs_bridge.mavlink.flyview import INT32_MAX, orbit_execution_status, orbit_from
from gcs_bridge.mavlink.framing import Framer
from gcs_bridge.mavlink.geodesy import reproject
from gcs_bridge.mavlink.protocol_version import MAVLink_protocol_version_message, decode_protocol_version, protocol_version
from gcs_bridge.mavlink.telemetry import TelemetryContext
from vehicle.guidance import Guidance, YawLaw, orbit_velocity, shape_reference
from vehicle.interface import Arm, FlightMode, OrbitCommand, Result, Takeoff
from vehicle.mathns import ARRAY
from vehicle.orbit import ORBIT_RADIUS_MIN_M, OrbitYaw
from vehicle.sim import Vehicle

CTX = TelemetryContext()


def _airborne() -> Vehicle:
    v = Vehicle()
    v.submit(Arm())
    v.submit(Takeoff(altitude_m=6.0))
    v.run_for(8.0)
    return v


def _fly(v: Vehicle, seconds: float, every_s: float = 0.5):
    out = []
    for _ in range(round(seconds / every_s)):
        v.run_for(every_s)
        out.append(v.snapshot())
    return out


def test_clockwise_orbit_holds_its_radius_speed_and_faces_the_centre():
    v = _airborne()
    assert v.submit(OrbitCommand(radius_m=10.0, speed_mps=3.0, centre_n_m=5.0, centre_e_m=0.0, down_m=-8.0)).accepted
    _fly(v, 20.0)                                                       # approach and settle
    snaps = _fly(v, 20.0)
    assert all(s.mode is FlightMode.ORBIT for s in snaps)
    radii = [math.hypot(s.position_ned_m[0] - 5.0, s.position_ned_m[1]) for s in snaps]
    assert max(abs(r - 10.0) for r in radii) < 1.0
    speeds = [math.hypot(*s.velocity_ned_mps[:2]) for s in snaps]
    assert 2.5 < min(speeds) and max(speeds) < 3.3
    assert all(abs(s.position_ned_m[2] + 8.0) < 0.3 for s in snaps)
    # clockwise seen from above: the bearing from the centre grows
    bearings = np.unwrap([math.atan2(s.position_ned_m[1], s.position_ned_m[0] - 5.0) for s in snaps])
    assert bearings[-1] - bearings[0] > 0.5 * (3.0 / 10.0) * 20.0
    for s in snaps:                                                   # front to the centre (PX4's default)
        to_centre = math.atan2(-s.position_ned_m[1], 5.0 - s.position_ned_m[0])
        assert abs(math.remainder(s.yaw_rad - to_centre, 2 * math.pi)) < math.radians(10)
    status = snaps[-1].orbit
    assert status.radius_m == 10.0 and (status.centre_n_m, status.centre_e_m, status.down_m) == (5.0, 0.0, -8.0)


def test_negative_radius_turns_counter_clockwise_and_nan_keeps_values():
    v = _airborne()
    v.submit(OrbitCommand(radius_m=-8.0, speed_mps=2.0, centre_n_m=0.0, centre_e_m=0.0))
    _fly(v, 15.0)
    snaps = _fly(v, 10.0)
    bearings = np.unwrap([math.atan2(s.position_ned_m[1], s.position_ned_m[0]) for s in snaps])
    assert bearings[-1] < bearings[0]
    assert snaps[-1].orbit.radius_m == -8.0
    assert v.submit(OrbitCommand(speed_mps=1.0)).accepted                # radius, centre kept
    v.run_for(0.1)
    assert v.snapshot().orbit.radius_m == -8.0 and v.snapshot().orbit.centre_n_m == 0.0


def test_orbit_limits_and_refusals():
    grounded = Vehicle()
    assert grounded.submit(OrbitCommand(radius_m=10.0)).result is Result.TEMPORARILY_REJECTED
    v = _airborne()
    assert v.submit(OrbitCommand(radius_m=10.0, speed_mps=15.0)).result is Result.DENIED     # >= MPC_XY_VEL_MAX
    assert v.submit(OrbitCommand(radius_m=2.0, speed_mps=5.0)).result is Result.DENIED       # v^2/r too high
    assert v.submit(OrbitCommand(radius_m=math.inf)).result is Result.DENIED
    assert v.submit(OrbitCommand(radius_m=10.0, yaw_behaviour=9)).result is Result.DENIED
    assert v.submit(OrbitCommand(radius_m=0.2, speed_mps=0.5)).accepted
    v.run_for(0.1)
    assert v.snapshot().orbit.radius_m == ORBIT_RADIUS_MIN_M                                 # clipped, as PX4
    assert v.snapshot().mode is FlightMode.ORBIT


def test_the_orbit_law_is_one_source_for_floats_and_arrays():
    g = Guidance(True, orbit_radius_m=10.0, orbit_speed_mps=3.0, orbit_centre_n_m=1.0, orbit_centre_e_m=-2.0,
                 orbit_approach_mps=5.0, yaw_law=YawLaw.TANGENT, yaw_rate_radps=1.0)
    xs, ys = np.array([11.0, 1.0, -30.0, 1.0]), np.array([-2.0, 12.0, 0.0, -2.0])
    vn, ve, _, _ = orbit_velocity(g, xs, ys, ARRAY)
    for k in range(len(xs)):
        sn, se, _, _ = orbit_velocity(g, float(xs[k]), float(ys[k]))
        assert (vn[k], ve[k]) == pytest.approx((sn, se), abs=1e-12)
    assert (vn[0], ve[0]) == pytest.approx((0.0, 3.0))                 # north of the centre, clockwise: east
    assert math.hypot(vn[2], ve[2]) <= math.hypot(3.0, 5.0) + 1e-9      # far away: radial part clipped
    ref, _, yaw = shape_reference(g, -5.0, 0.0, -5.0, 0.0, 0.004, x_n_m=11.0, y_e_m=-2.0)
    assert math.isnan(ref.pos_n) and ref.vel_e == pytest.approx(3.0) and yaw == pytest.approx(0.004)


def test_do_orbit_is_read_from_both_command_forms():
    lat, lon = reproject(CTX.map_ref, 20.0, -10.0)
    args = CommandArgs(mavlink2.MAV_CMD_DO_ORBIT, (-15.0, 4.0, OrbitYaw.FRONT_TANGENT, 0.0, round(lat * 1e7),
                                                   round(lon * 1e7), CTX.home_alt_m + 9.0), mavlink2.MAV_FRAME_GLOBAL_INT)
    o = orbit_from(args, CTX)
    assert (o.radius_m, o.speed_mps, o.yaw_behaviour) == (-15.0, 4.0, 3)
    assert (o.centre_n_m, o.centre_e_m, o.down_m) == pytest.approx((20.0, -10.0, -9.0), abs=0.02)
    keep = orbit_from(CommandArgs(34, (math.nan,) * 7, None), CTX)
    assert keep == OrbitCommand()
    kept_int = orbit_from(CommandArgs(34, (5.0, math.nan, math.nan, 0.0, INT32_MAX, INT32_MAX, math.nan),
                                      mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT), CTX)
    assert kept_int.centre_n_m is None and kept_int.radius_m == 5.0
    assert "frame" in orbit_from(CommandArgs(34, (5.0,) * 7, mavlink2.MAV_FRAME_LOCAL_NED), CTX)


def test_orbit_execution_status_as_px4_fills_it():
    v = _airborne()
    v.submit(OrbitCommand(radius_m=-6.0, speed_mps=2.0, centre_n_m=3.0, centre_e_m=4.0, down_m=-7.0))
    v.run_for(0.1)
    msg = orbit_execution_status(v.snapshot(), CTX)
    lat, lon = reproject(CTX.map_ref, 3.0, 4.0)
    assert msg.radius == -6.0 and msg.frame == mavlink2.MAV_FRAME_GLOBAL
    assert (msg.x, msg.y) == (round(lat * 1e7), round(lon * 1e7)) and msg.z == pytest.approx(CTX.home_alt_m + 7.0)


def test_protocol_version_frames_as_mavgen_would():
    # the CRC extra mavgen derives from common.xml's definition of message 300
    crc = x25crc(b"PROTOCOL_VERSION ")
    for kind, name, length in (("uint16_t", "version", 0), ("uint16_t", "min_version", 0),
                               ("uint16_t", "max_version", 0), ("uint8_t", "spec_version_hash", 8),
                               ("uint8_t", "library_version_hash", 8)):
        crc.accumulate_str(kind + " ")
        crc.accumulate_str(name + " ")
        if length:
            crc.accumulate([length])
    assert MAVLink_protocol_version_message.crc_extra == (crc.crc & 0xFF) ^ (crc.crc >> 8)
    frame = Framer(1, 1).frame(protocol_version())
    assert frame[0] == 0xFD and int.from_bytes(frame[7:10], "little") == 300
    # pymavlink's own packer gives the same bytes
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    assert protocol_version().pack(mav) == frame
    got = decode_protocol_version(frame[10:10 + frame[1]])
    assert (got.version, got.min_version, got.max_version) == (200, 100, 200)


def test_a_swarm_vehicle_orbits_breaches_and_returns_as_its_solo_twin():
    """Orbit, fence and rally are per-vehicle decisions over the shared shaper: vehicle k
    of a fleet follows a solo vehicle given the same commands, to the same numbers."""
    from test_fleet import _assert_same_snapshot

    from vehicle.fleet import Fleet
    from vehicle.geofence import FenceCircle, Geofence
    from vehicle.interface import UseGeofence, UseRallyPoints
    from vehicle.params import ParameterStore
    from vehicle.rally import RallyPoint

    params = {"GF_ACTION": 3.0, "RTL_RETURN_ALT": 7.0}
    fleet = Fleet(2, seeds=[0, 1], params=[ParameterStore(params), ParameterStore(params)])
    solo = Vehicle(seed=1, params=ParameterStore(params))
    script = {
        100: [Arm()], 200: [Takeoff(altitude_m=6.0)],
        300: [UseGeofence(Geofence((), (FenceCircle(True, 0.0, 0.0, 25.0),))),
              UseRallyPoints((RallyPoint(15.0, 0.0),))],
        9_000: [OrbitCommand(radius_m=-10.0, speed_mps=3.0, centre_n_m=18.0, centre_e_m=0.0,
                             yaw_behaviour=OrbitYaw.FRONT_TANGENT)],
    }
    worst, modes = 0.0, set()
    for step in range(60_000):
        for cmd in script.get(step, []):
            assert fleet.vehicle(1).submit(cmd) == solo.submit(cmd)
        fleet.step()
        solo.step()
        if step % 100 == 0:
            a, b = fleet.vehicle(1).state()[:3], solo.plant.state[:3]
            worst = max(worst, max(abs(x - y) for x, y in zip(a, b)))
            modes.add(solo.snapshot().mode)
        if step % 5000 == 2500:
            _assert_same_snapshot(fleet.vehicle(1).snapshot(), solo.snapshot())
    assert worst < 1e-9
    assert {FlightMode.ORBIT, FlightMode.RTL} <= modes            # the orbit crossed the fence: RTL
    assert fleet.vehicle(0).snapshot().mode is FlightMode.HOLD    # the other vehicle was not commanded


def test_switching_to_orbit_by_mode_starts_px4s_default_orbit():
    from vehicle.interface import SetMode

    v = _airborne()
    assert v.submit(SetMode(FlightMode.ORBIT)).accepted
    v.run_for(0.1)
    orbit = v.snapshot().orbit
    assert v.snapshot().mode is FlightMode.ORBIT and orbit.radius_m == ORBIT_RADIUS_MIN_M
    assert orbit.centre_n_m == pytest.approx(v.snapshot().position_ned_m[0] - 1.0, abs=0.05)
    assert v.submit(OrbitCommand(radius_m=5.0, down_m=2.0)).result is Result.DENIED         # below home


def test_autopilot_version_claims_fence_and_rally():
    """QGC hides the fence and rally editors unless AUTOPILOT_VERSION claims them."""
    from gcs_bridge.mavlink.commands import CAPABILITIES

    assert CAPABILITIES & mavlink2.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
    assert CAPABILITIES & mavlink2.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY


def _node_and_vehicle():
    from gcs_bridge.mavlink.node import MavlinkNode
    from gcs_bridge.mavlink.telemetry import GCS_RATES_HZ, ONBOARD_RATES_HZ

    v = _airborne()
    return MavlinkNode(v, CTX, {"gcs": GCS_RATES_HZ, "api": ONBOARD_RATES_HZ}), v



def test_any_orbit_or_set_home_parameters_get_one_ack_and_never_raise():
    hypothesis = pytest.importorskip("hypothesis")
    from hypothesis import given, settings, strategies as st

    from gcs_bridge.mavlink.node import Peer

    node, v = _node_and_vehicle()
    peer = Peer("api", ("127.0.0.1", 40000))
    floats = st.floats(allow_nan=True, allow_infinity=True, width=32)
    ints = st.integers(-2**31, 2**31 - 1)
    mav = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)

    @settings(max_examples=150, deadline=None, derandomize=True)
    @given(st.sampled_from([mavlink2.MAV_CMD_DO_ORBIT, mavlink2.MAV_CMD_DO_SET_HOME]), st.booleans(),
           st.lists(floats, min_size=5, max_size=5), ints, ints,
           st.sampled_from([0, 3, 5, 6, 1, 99]))
    def check(command, as_int, p, x, y, frame):
        if as_int:
            msg = mavlink2.MAVLink_command_int_message(1, 1, frame, command, 0, 0, *p[:4], x, y, p[4])
        else:
            msg = mavlink2.MAVLink_command_long_message(1, 1, command, 0, *p[:4], float(x) / 1e7, float(y) / 1e7, p[4])
        msg = mav.decode(bytearray(msg.pack(mav)))         # as it arrives: float32 params
        out = node.handle(msg, v.time_s, peer)
        acks = [o.message for o in out if o.message.get_type() == "COMMAND_ACK"]
        assert len(acks) == 1 and acks[0].command == command
        v.run_for(0.02)                                    # the vehicle keeps flying whatever was accepted

    check()
    assert v.snapshot().armed
