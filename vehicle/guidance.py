"""Reference shaping between a flight mode's decisions: pure, for floats or arrays.

A flight mode decides rarely -- on a command, a setpoint, a timer, or when a
watched condition comes true -- and each decision is a :class:`Guidance` (what
the controller's reference does until the next decision) and a :class:`Watch`
(what would make the mode decide again). Every control step,
:func:`shape_reference` moves the altitude and yaw references as the guidance
says, and :func:`wake` tells which vehicles' modes must decide again. Both take
the math namespace (:mod:`vehicle.mathns`), so a swarm runs them over arrays
for all its vehicles at once and calls into per-vehicle mode logic only for
the few that woke.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

from vehicle.control import Reference, wrap_pi
from vehicle.mathns import SCALAR

# Velocity commands move the altitude reference; it never runs further than
# this from the vehicle (no wind-up against a limit).
Z_REF_LEAD_MAX_M = 1.0
# Descending references stop this far below the ground (the ground stops the vehicle).
Z_REF_BELOW_GROUND_M = 0.3
YAW_REF_LEAD_MAX_RAD = 0.5
# On the ground: the skids this close to the ground and this slow.
GROUND_TOL_M = 0.01
LANDED_SPEED_MPS = 0.15


class ZLaw(enum.IntEnum):
    RAMP = 0        # towards z_target_m at a limited, smoothly ending rate (+ vz_ff_mps)
    DESCEND = 1     # down at vz_mps, ending Z_REF_BELOW_GROUND_M below the ground
    VELOCITY = 2    # at vz_mps, never more than Z_REF_LEAD_MAX_M from the vehicle


class YawLaw(enum.IntEnum):
    HOLD = 0        # keep the yaw reference
    SLEW = 1        # towards yaw_target_rad at up to yaw_rate_radps
    RATE = 2        # turn at yaw_rate_radps, never more than YAW_REF_LEAD_MAX_RAD ahead
    FACE_CENTRE = 3  # as SLEW, the target the orbit centre's bearing from the vehicle, each step
    TANGENT = 4      # as SLEW, the target along the orbit's direction of travel, each step


@dataclass(frozen=True, slots=True)
class Guidance:
    """What the reference does until the mode decides again. NaN position: that
    axis follows its velocity. ``flying`` False: the rotors idle (or stop, when
    disarmed) and the altitude reference follows the vehicle."""

    flying: bool = False
    z_law: int = ZLaw.RAMP
    z_target_m: float = 0.0
    z_up_mps: float = 0.0
    z_down_mps: float = 0.0
    z_gain: float = 0.0
    vz_mps: float = 0.0
    vz_ff_mps: float = 0.0
    pos_n_m: float = math.nan
    pos_e_m: float = math.nan
    vel_n_mps: float = 0.0
    vel_e_mps: float = 0.0
    speed_max_mps: float = 12.0
    yaw_law: int = YawLaw.HOLD
    yaw_target_rad: float = 0.0
    yaw_rate_radps: float = 0.0
    # an offboard attitude setpoint, passed to the controller as it is (NaN: none)
    roll_rad: float = math.nan
    pitch_rad: float = math.nan
    thrust_fraction: float = math.nan
    p_radps: float = math.nan
    q_radps: float = math.nan
    r_radps: float = math.nan
    # an orbit (DO_ORBIT) around a centre; radius 0: none. Speed signed, + clockwise from above.
    orbit_radius_m: float = 0.0
    orbit_speed_mps: float = 0.0
    orbit_centre_n_m: float = 0.0
    orbit_centre_e_m: float = 0.0
    orbit_approach_mps: float = 0.0      # the most the radial correction may ask


@dataclass(frozen=True, slots=True)
class Watch:
    """What makes a mode decide again (any of them). Disabled by its default."""

    at_s: float = math.inf                 # a timer
    z_at_most_m: float = -math.inf         # NED z <= this (higher than an altitude) ...
    z_ref_within_m: float = math.inf       # ... and |z_ref - z_target| below this
    near_radius_m: float = 0.0             # within this of (pos_n, pos_e) ...
    near_speed_mps: float = 0.0            # ... and slower than this horizontally
    ground_change: bool = False            # on-the-ground differs from ground_seen
    ground_seen: bool = False
    battery_below: float = -math.inf       # the battery's remaining fraction below this
    roll_above_rad: float = math.inf       # |roll| beyond this (crash detection: a flip) ...
    pitch_above_rad: float = math.inf      # ... or |pitch| beyond this
    impact_speed_mps: float = math.inf     # descending faster than this ...
    impact_lookahead_s: float = 0.0        # ... and reaching the ground within this (an impact coming)


def on_ground(z_d_m, vz_d_mps, ns=SCALAR):
    """The skids on the ground and still (the landing detector's raw condition)."""
    return (z_d_m >= -GROUND_TOL_M) & (abs(vz_d_mps) < LANDED_SPEED_MPS)


def orbit_velocity(g: Guidance, x_n_m, y_e_m, ns=SCALAR):
    """PX4's FlightTaskOrbit circle law: the tangential speed plus (radius - distance)
    towards the circle (clipped to orbit_approach_mps), and the unit vector from the
    centre to the vehicle: (vel_n, vel_e, u_n, u_e)."""
    c2p_n, c2p_e = x_n_m - g.orbit_centre_n_m, y_e_m - g.orbit_centre_e_m
    dist = ns.hypot(c2p_n, c2p_e)
    away = dist > 1e-6
    safe = ns.where(away, dist, 1.0)
    u_n, u_e = ns.where(away, c2p_n / safe, 1.0), ns.where(away, c2p_e / safe, 0.0)
    radial = ns.clip(g.orbit_radius_m - dist, -g.orbit_approach_mps, g.orbit_approach_mps)
    v = g.orbit_speed_mps
    return -u_e * v + radial * u_n, u_n * v + radial * u_e, u_n, u_e


def shape_reference(g: Guidance, z_ref, yaw_ref, z_d_m, yaw_rad, dt_s: float, ns=SCALAR, x_n_m=0.0, y_e_m=0.0):
    """One control step of reference shaping: (Reference, new z_ref, new yaw_ref).
    ``x_n_m``, ``y_e_m``: where the vehicle is (an orbit's law needs it)."""
    # altitude
    ramp_rate = ns.clip(g.z_gain * (g.z_target_m - z_ref), -g.z_up_mps, g.z_down_mps)
    z_ramp = z_ref + ramp_rate * dt_s
    z_descend = ns.minimum(z_ref + g.vz_mps * dt_s, Z_REF_BELOW_GROUND_M)
    z_velocity = ns.minimum(ns.clip(z_ref + g.vz_mps * dt_s, z_d_m - Z_REF_LEAD_MAX_M, z_d_m + Z_REF_LEAD_MAX_M),
                            Z_REF_BELOW_GROUND_M)
    ramp = g.z_law == ZLaw.RAMP
    z_new = ns.where(ramp, z_ramp, ns.where(g.z_law == ZLaw.DESCEND, z_descend, z_velocity))
    z_new = ns.where(g.flying, z_new, z_d_m)
    vz_ref = ns.where(ramp, ramp_rate + g.vz_ff_mps, g.vz_mps)
    # an orbit: velocity around the centre, position free; yaw targets that follow the vehicle
    orbit = g.orbit_radius_m > 0.0
    if orbit if isinstance(orbit, bool) else orbit.any():     # most steps of most swarms: nobody orbits
        o_vn, o_ve, u_n, u_e = orbit_velocity(g, x_n_m, y_e_m, ns)
        vel_n, vel_e = ns.where(orbit, o_vn, g.vel_n_mps), ns.where(orbit, o_ve, g.vel_e_mps)
        pos_n, pos_e = ns.where(orbit, math.nan, g.pos_n_m), ns.where(orbit, math.nan, g.pos_e_m)
        cw = ns.where(g.orbit_speed_mps < 0.0, -1.0, 1.0)
        face, tangent = g.yaw_law == YawLaw.FACE_CENTRE, g.yaw_law == YawLaw.TANGENT
        yaw_target = ns.where(face, ns.atan2(-u_e, -u_n), ns.where(tangent, ns.atan2(cw * u_n, -cw * u_e),
                                                                    g.yaw_target_rad))
        slew = (g.yaw_law == YawLaw.SLEW) | face | tangent
    else:
        vel_n, vel_e, pos_n, pos_e = g.vel_n_mps, g.vel_e_mps, g.pos_n_m, g.pos_e_m
        yaw_target, slew = g.yaw_target_rad, g.yaw_law == YawLaw.SLEW
    # yaw
    step_max = g.yaw_rate_radps * dt_s
    slew_step = ns.clip(wrap_pi(yaw_target - yaw_ref), -abs(step_max), abs(step_max))
    yaw_slew = wrap_pi(yaw_ref + slew_step)
    lead = ns.clip(wrap_pi(yaw_ref + step_max - yaw_rad), -YAW_REF_LEAD_MAX_RAD, YAW_REF_LEAD_MAX_RAD)
    yaw_turn = wrap_pi(yaw_rad + lead)
    turn = g.yaw_law == YawLaw.RATE
    yaw_new = ns.where(slew, yaw_slew, ns.where(turn, yaw_turn, yaw_ref))
    yaw_rate_ref = ns.where(slew, slew_step / dt_s, ns.where(turn, g.yaw_rate_radps, 0.0))
    ref = Reference(z_ref=z_new, vz_ref=vz_ref, vel_n=vel_n, vel_e=vel_e, pos_n=pos_n,
                    pos_e=pos_e, yaw_ref=yaw_new, yaw_rate_ref=yaw_rate_ref, speed_max=g.speed_max_mps,
                    roll_ref=g.roll_rad, pitch_ref=g.pitch_rad, thrust_fraction=g.thrust_fraction,
                    p_ref=g.p_radps, q_ref=g.q_radps, r_ref=g.r_radps)
    return ref, z_new, yaw_new


def wake(w: Watch, g: Guidance, now_s: float, x_n_m, y_e_m, z_d_m, vx_n_mps, vy_e_mps, vz_d_mps, z_ref,
         battery_remaining, roll_rad=0.0, pitch_rad=0.0, ns=SCALAR):
    """Whether the mode must decide again now (a bool, or one per vehicle)."""
    timer = now_s >= w.at_s
    altitude = (z_d_m <= w.z_at_most_m) & (abs(z_ref - g.z_target_m) < w.z_ref_within_m)
    near = (ns.hypot(x_n_m - g.pos_n_m, y_e_m - g.pos_e_m) < w.near_radius_m) \
        & (ns.hypot(vx_n_mps, vy_e_mps) < w.near_speed_mps)
    ground = w.ground_change & (on_ground(z_d_m, vz_d_mps, ns) != w.ground_seen)
    tilt = (abs(roll_rad) > w.roll_above_rad) | (abs(pitch_rad) > w.pitch_above_rad)
    impact = (vz_d_mps >= w.impact_speed_mps) & (z_d_m + vz_d_mps * w.impact_lookahead_s >= 0.0)
    return timer | altitude | near | ground | (battery_remaining < w.battery_below) | tilt | impact
