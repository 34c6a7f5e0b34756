"""External setpoints (OFFBOARD): their validation and their frames.

One code path for every bridge: a setpoint from MAVLink or zenoh is checked
here (values, then limits) and turned into local NED at the instant it
arrives. BODY_NED positions are offsets from the vehicle, and BODY_NED
velocities and yaw are turned with the vehicle's yaw at receipt.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from vehicle.control import Estimate, wrap_pi
from vehicle.dynamics import euler_from_quaternion
from vehicle.interface import AttitudeSetpoint, Setpoint, SetpointFrame
from vehicle.params import ParamValues


@dataclass(frozen=True, slots=True)
class NedSetpoint:
    """A validated setpoint turned into local NED at the instant it arrived."""

    position_m: tuple[float | None, float | None, float | None]
    velocity_mps: tuple[float | None, float | None, float | None]
    yaw_rad: float | None
    yaw_rate_radps: float | None
    original: Setpoint


def check_values(sp: Setpoint) -> str:
    """Why a setpoint's values are unusable (nothing commanded, not a finite number), or ''."""
    named = [("x", sp.position_m[0]), ("y", sp.position_m[1]), ("z", sp.position_m[2]),
             ("vx", sp.velocity_mps[0]), ("vy", sp.velocity_mps[1]), ("vz", sp.velocity_mps[2]),
             ("yaw", sp.yaw_rad), ("yaw_rate", sp.yaw_rate_radps)]
    used = [(n, v) for n, v in named if v is not None]
    if not used:
        return "setpoint rejected: it commands nothing"
    for n, v in used:
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
            return f"setpoint rejected: {n} is not a finite number ({v!r})"
    return ""



def check_limits(sp: Setpoint, ned: NedSetpoint, pv: ParamValues) -> str:
    """Why a setpoint of finite values (as sent, and in NED) is beyond a limit, or ''."""
    vx, vy, vz = (0.0 if v is None else v for v in sp.velocity_mps)
    vmax = pv["MPC_XY_VEL_MAX"]
    if math.hypot(vx, vy) > vmax:
        return f"setpoint rejected: horizontal speed {math.hypot(vx, vy):.2f} m/s > MPC_XY_VEL_MAX {vmax:g}"
    if -vz > pv["MPC_Z_VEL_MAX_UP"]:
        return f"setpoint rejected: climb rate {-vz:.2f} m/s > MPC_Z_VEL_MAX_UP {pv['MPC_Z_VEL_MAX_UP']:g}"
    if vz > pv["MPC_Z_VEL_MAX_DN"]:
        return f"setpoint rejected: descent rate {vz:.2f} m/s > MPC_Z_VEL_MAX_DN {pv['MPC_Z_VEL_MAX_DN']:g}"
    if sp.yaw_rate_radps is not None and abs(sp.yaw_rate_radps) > pv.yaw_rate_max_radps:
        return (f"setpoint rejected: yaw rate {math.degrees(abs(sp.yaw_rate_radps)):.0f} deg/s"
                f" > MC_YAWRATE_MAX {pv['MC_YAWRATE_MAX']:g}")
    if any(v is not None for v in sp.position_m):
        n, e, z = ned.position_m
        if math.hypot(n or 0.0, e or 0.0) > pv["MQ_POS_MAX"]:
            return f"setpoint rejected: position {math.hypot(n or 0.0, e or 0.0):.0f} m from home > MQ_POS_MAX {pv['MQ_POS_MAX']:g}"
        if z is not None and -z > pv["MQ_ALT_MAX"]:
            return f"setpoint rejected: altitude {-z:.1f} m > MQ_ALT_MAX {pv['MQ_ALT_MAX']:g}"
        if z is not None and z > 0.0:
            return f"setpoint rejected: z = {z:.2f} m is below the ground (NED, z down)"
    return ""



def to_ned(sp: Setpoint, est: Estimate) -> NedSetpoint:
    if sp.frame is SetpointFrame.LOCAL_NED:
        return NedSetpoint(sp.position_m, sp.velocity_mps, sp.yaw_rad, sp.yaw_rate_radps, sp)
    # BODY_NED: axes yawed with the vehicle at receipt; positions are offsets
    c, s = math.cos(est.yaw), math.sin(est.yaw)

    def rot(a, b):
        if a is None and b is None:
            return None, None
        a0, b0 = a or 0.0, b or 0.0
        return c * a0 - s * b0, s * a0 + c * b0

    pn, pe = rot(sp.position_m[0], sp.position_m[1])
    if pn is not None:
        pn, pe = est.x + pn, est.y + pe
    pz = None if sp.position_m[2] is None else est.z + sp.position_m[2]
    vn, ve = rot(sp.velocity_mps[0], sp.velocity_mps[1])
    yaw = None if sp.yaw_rad is None else wrap_pi(est.yaw + sp.yaw_rad)
    return NedSetpoint((pn, pe, pz), (vn, ve, sp.velocity_mps[2]), yaw, sp.yaw_rate_radps, sp)


# An attitude this far from level leaves the Euler-angle attitude law's domain
# (Eq. 33 is singular at pitch +-90 deg).
ATTITUDE_TILT_MAX_RAD = math.radians(80.0)


@dataclass(frozen=True, slots=True)
class NedAttitude:
    """A validated attitude setpoint: Euler angles of its quaternion (or body rates),
    and its thrust in newtons."""

    roll_rad: float | None
    pitch_rad: float | None
    yaw_rad: float | None
    body_rates_radps: tuple[float | None, float | None, float | None]
    thrust_fraction: float | None
    original: AttitudeSetpoint


def check_attitude(sp: AttitudeSetpoint, pv: ParamValues) -> str:
    """Why an attitude setpoint is unusable (nothing commanded, not finite, out of range), or ''."""
    named = [("thrust", sp.thrust)] + [(f"q[{i}]", v) for i, v in enumerate(sp.q_wxyz or ())] + \
        [(n, v) for n, v in zip(("roll_rate", "pitch_rate", "yaw_rate"), sp.body_rates_frd_radps)]
    used = [(n, v) for n, v in named if v is not None]
    if sp.q_wxyz is None and all(r is None for r in sp.body_rates_frd_radps):
        return "attitude setpoint rejected: it commands neither an attitude nor a body rate"
    for n, v in used:
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
            return f"attitude setpoint rejected: {n} is not a finite number ({v!r})"
    if sp.thrust is not None and not 0.0 <= sp.thrust <= 1.0:
        return f"attitude setpoint rejected: thrust {sp.thrust:g} is outside 0..1"
    if sp.q_wxyz is not None:
        norm = math.sqrt(sum(v * v for v in sp.q_wxyz))
        if not 0.9 <= norm <= 1.1:
            return f"attitude setpoint rejected: the quaternion's norm is {norm:.3f}, not 1"
        w, x, y, z = (v / norm for v in sp.q_wxyz)
        tilt = math.acos(max(-1.0, min(1.0, 1.0 - 2.0 * (x * x + y * y))))
        if tilt > ATTITUDE_TILT_MAX_RAD:
            return (f"attitude setpoint rejected: tilt {math.degrees(tilt):.0f} deg"
                    f" > {math.degrees(ATTITUDE_TILT_MAX_RAD):.0f} deg")
        return ""
    limits = (("roll", "MC_ROLLRATE_MAX"), ("pitch", "MC_PITCHRATE_MAX"), ("yaw", "MC_YAWRATE_MAX"))
    for rate, (axis, name) in zip(sp.body_rates_frd_radps, limits):
        if rate is not None and abs(rate) > math.radians(pv[name]):
            return f"attitude setpoint rejected: {axis} rate {math.degrees(abs(rate)):.0f} deg/s > {name} {pv[name]:g}"
    return ""


def attitude_to_ned(sp: AttitudeSetpoint) -> NedAttitude:
    """Euler angles of the attitude (PX4 uses the attitude and ignores the rates when
    both are given), or the body rates alone."""
    if sp.q_wxyz is not None:
        norm = math.sqrt(sum(v * v for v in sp.q_wxyz))
        roll, pitch, yaw = euler_from_quaternion(*(v / norm for v in sp.q_wxyz))
        return NedAttitude(roll, pitch, yaw, (None, None, None), sp.thrust, sp)
    return NedAttitude(None, None, None, sp.body_rates_frd_radps, sp.thrust, sp)
