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
from vehicle.interface import Setpoint, SetpointFrame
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
