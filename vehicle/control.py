"""The paper's sequential nonlinear controller, as small pure functions.

Chain (one control step): reference -> position hold (outer P loop) ->
velocity error -> desired roll/pitch (Eqs. 25-28, sign-corrected, tilt
limited) -> altitude by feedback linearization + PD (Eqs. 23-24) -> attitude
by exact feedback linearization (Eq. 33) with pole placement on the decoupled
double integrators (Eq. 34) -> mixer (inverse of the input map, saturation
with thrust and roll/pitch ahead of yaw) -> ESC (propeller speed -> voltage).

Sign conventions (DESIGN.md): NED world, FRD body, thrust along -z_body.

Every law takes ``ns`` (:mod:`vehicle.mathns`): the same functions step one
vehicle on floats and a swarm on numpy arrays (one element per vehicle). Value
branches are selects, and a reference's "no target" is NaN, never None.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from vehicle.airframe import Airframe
from vehicle.dynamics import euler_rates_from_body_rates
from vehicle.mathns import SCALAR
from vehicle.motor import steady_voltage_v
from vehicle.params import ParamValues


# ---- Eq. 33: the linearizing law and its coefficients ---------------------------


@dataclass(frozen=True, slots=True)
class RotationalLaw:
    """Coefficients of the exact linearizing law (Eq. 33), computed from the airframe.

    u2 = roll_coupling  * r q + roll_gain  * pdot_d    (paper: 0.0530 x6 x4 + 0.0513 w1)
    u3 = pitch_coupling * r p + pitch_gain * qdot_d    (paper: -0.0517 x6 x2 + 0.0500 w2)
    u4 = yaw_coupling   * p q + yaw_gain   * rdot_d    (paper: -0.0004 x2 x4 + 0.0309 w3)

    These are E^-1 and -E^-1 L_f^2 h of Eqs. 32-33, with the decoupling matrix
    E = diag(l/Jx, l/Jy, 1/Jz): u2, u3 act at the arm l; u4 is a torque (Eq. 22;
    the l in Eq. 30's last row is a typo, as the paper's numeric law shows).
    """

    roll_coupling: float
    roll_gain: float
    pitch_coupling: float
    pitch_gain: float
    yaw_coupling: float
    yaw_gain: float

    @classmethod
    def from_airframe(cls, af: Airframe) -> RotationalLaw:
        l_, jx, jy, jz = af.arm_length_m, af.inertia_x_kgm2, af.inertia_y_kgm2, af.inertia_z_kgm2
        return cls(
            roll_coupling=-(jy - jz) / l_,
            roll_gain=jx / l_,
            pitch_coupling=-(jz - jx) / l_,
            pitch_gain=jy / l_,
            yaw_coupling=-(jx - jy),
            yaw_gain=jz,
        )

    def decoupling_matrix(self) -> tuple[tuple[float, float, float], ...]:
        """E of Eq. 32 (input gains of the second output derivatives)."""
        return ((1.0 / self.roll_gain, 0.0, 0.0), (0.0, 1.0 / self.pitch_gain, 0.0), (0.0, 0.0, 1.0 / self.yaw_gain))


def pd_gains_from_poles(pole1: float, pole2: float) -> tuple[float, float]:
    """(kp, kd) placing the poles of e'' + kd e' + kp e = 0 at pole1, pole2 (Eq. 34)."""
    if not (pole1 < 0.0 and pole2 < 0.0):
        raise ValueError(f"poles must be negative real numbers, got {pole1}, {pole2}")
    return pole1 * pole2, -(pole1 + pole2)


def euler_accel_command(angle: float, rate: float, angle_ref: float, rate_ref: float,
                        accel_ref: float, kp: float, kd: float) -> float:
    """w_i of Eq. 34: y'' = w makes the error obey e'' + kd e' + kp e = 0."""
    return accel_ref - kd * (rate - rate_ref) - kp * (angle - angle_ref)


def linearizing_torques(law: RotationalLaw, roll: float, pitch: float,
                        p: float, q: float, r: float,
                        droll: float, dpitch: float, dyaw: float,
                        w1: float, w2: float, w3: float,
                        euler_kinematics: bool = True, ns=SCALAR) -> tuple[float, float, float]:
    """(u2, u3, u4) of Eq. 33 making the Euler angles obey (roll, pitch, yaw)'' = w.

    With ``euler_kinematics=False`` (the paper's reduced model, where p, q, r
    *are* the Euler rates) this is Eq. 33 exactly. On the full plant the body
    rates and Euler rates differ by W(roll, pitch); the same law is applied to
    the body angular acceleration that realizes w:
    omega_dot_d = W^-1 w + d/dt(W^-1) euler_dot. At hover W = I and the two agree.
    """
    if euler_kinematics:
        sr, cr = ns.sin(roll), ns.cos(roll)
        sp, cp = ns.sin(pitch), ns.cos(pitch)
        pd = w1 - cp * dpitch * dyaw - sp * w3
        qd = (-sr * droll * dpitch + cr * w2 + cr * droll * cp * dyaw
              - sr * sp * dpitch * dyaw + sr * cp * w3)
        rd = (-cr * droll * dpitch - sr * w2 - sr * droll * cp * dyaw
              - cr * sp * dpitch * dyaw + cr * cp * w3)
    else:
        pd, qd, rd = w1, w2, w3
    return (
        law.roll_coupling * r * q + law.roll_gain * pd,
        law.pitch_coupling * r * p + law.pitch_gain * qd,
        law.yaw_coupling * p * q + law.yaw_gain * rd,
    )


# ---- Eqs. 23-24: altitude ----------------------------------------------------


def altitude_thrust(z: float, vz: float, z_ref: float, vz_ref: float, roll: float, pitch: float,
                    kp: float, kd: float, mass: float, gravity: float, thrust_max: float, ns=SCALAR) -> float:
    """u1 of Eq. 23 with the PD of Eq. 24, z down (NED), saturated to [0, thrust_max].

    v = Kd (z' - z'_ref) + Kp (z - z_ref); u1 = (m g + v) / (cos roll cos pitch), so
    z'' = g - cos roll cos pitch u1 / m = -v / m. With z'_ref = 0 this is Eq. 24.
    """
    v = kd * (vz - vz_ref) + kp * (z - z_ref)
    tilt = ns.maximum(ns.cos(roll) * ns.cos(pitch), 0.2)     # Eq. 23 needs cos roll cos pitch != 0
    u1 = (mass * gravity + v) / tilt
    return ns.clip(u1, 0.0, thrust_max)


# ---- Eqs. 25-28: velocity error -> desired roll/pitch --------------------------


def attitude_from_velocity_error(vx: float, vy: float, vx_ref: float, vy_ref: float, yaw: float,
                                 u1: float, k1: float, k2: float, mass: float, gravity: float,
                                 tilt_max: float, ns=SCALAR) -> tuple[float, float]:
    """(roll_d, pitch_d) from the velocity errors (Eqs. 25-28), sign-corrected, tilt limited.

    The desired horizontal acceleration K e is limited to g tan(tilt_max) in
    norm (direction kept). With s_x = m a_x / u1, s_y = m a_y / u1, inverting
    the sign-correct Eqs. 17-18 gives
        roll_d  = asin(s_y cos yaw - s_x sin yaw)
        pitch_d = asin(-(s_x cos yaw + s_y sin yaw) / cos roll_d)
    the non-singular form (the paper's Eq. 28 divides by cos yaw).
    """
    ax = k1 * (vx_ref - vx)                       # Eqs. 25-26 times K1, K2
    ay = k2 * (vy_ref - vy)
    a_max = gravity * ns.tan(tilt_max)
    a = ns.hypot(ax, ay)
    over = a > a_max
    scale = ns.where(over, a_max / ns.where(over, a, 1.0), 1.0)
    ax = ax * scale
    ay = ay * scale
    u1 = ns.maximum(u1, 1e-6)
    sx = mass * ax / u1
    sy = mass * ay / u1
    sy_, cy_ = ns.sin(yaw), ns.cos(yaw)
    roll_d = ns.asin(ns.clip(sy * cy_ - sx * sy_, -1.0, 1.0))
    pitch_d = ns.asin(ns.clip(-(sx * cy_ + sy * sy_) / ns.cos(roll_d), -1.0, 1.0))
    return ns.clip(roll_d, -tilt_max, tilt_max), ns.clip(pitch_d, -tilt_max, tilt_max)


def position_to_velocity(pos_n: float, pos_e: float, x: float, y: float, gain: float,
                         v_ff_n: float, v_ff_e: float, speed_max: float, ns=SCALAR) -> tuple[float, float]:
    """Outer position-hold loop, per axis: P on the error plus feed-forward; an axis
    with no position target (NaN) passes its velocity through. Norm-limited to speed_max."""
    vn = ns.where(ns.isnan(pos_n), v_ff_n, v_ff_n + gain * (pos_n - x))
    ve = ns.where(ns.isnan(pos_e), v_ff_e, v_ff_e + gain * (pos_e - y))
    v = ns.hypot(vn, ve)
    over = v > speed_max
    scale = ns.where(over, speed_max / ns.where(over, v, 1.0), 1.0)
    return vn * scale, ve * scale


def wrap_pi(angle: float) -> float:
    """Angle in [-pi, pi)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


# ---- mixer and ESC -------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class MixerOutput:
    rotor_speed_sq: tuple[float, float, float, float]    # Omega_i^2, (rad/s)^2
    attitude_saturated: bool                             # roll/pitch had to be scaled
    yaw_saturated: bool                                  # yaw could not be met in full


def mix(u1, u2, u3, u4, k_thrust, k_drag, speed_sq_min, speed_sq_max, ns=SCALAR) -> MixerOutput:
    """Invert u = M Omega^2 (the paper's input definitions) with prioritized saturation.

    Roll/pitch first (scaled down only if their spread alone does not fit), then
    collective thrust (shifted to fit), then yaw (scaled by the largest factor in
    [0, 1] that keeps every rotor in range), so yaw is what gives way.
    """
    t = u1 / k_thrust
    a = u2 / k_thrust
    b = u3 / k_thrust
    c = u4 / k_drag
    # roll/pitch parts per motor (1 front, 2 right, 3 rear, 4 left): (b/2, -a/2, -b/2, a/2),
    # symmetric, so their spread is max(|a|, |b|) and their extremes +-half of it
    span = speed_sq_max - speed_sq_min
    rp_spread = ns.maximum(abs(a), abs(b))
    attitude_saturated = rp_spread > span
    k = ns.where(attitude_saturated, span / ns.where(attitude_saturated, rp_spread, 1.0), 1.0)
    rp = (0.5 * b * k, -0.5 * a * k, -0.5 * b * k, 0.5 * a * k)
    rp_max = 0.5 * rp_spread * k
    base = 0.25 * t
    hi = base + rp_max
    lo = base - rp_max
    base = ns.where(hi > speed_sq_max, base - (hi - speed_sq_max),
                    ns.where(lo < speed_sq_min, base + (speed_sq_min - lo), base))
    # yaw parts: 1 and 3 clockwise (negative yaw torque), 2 and 4 counter-clockwise
    cw, ccw = -0.25 * c, 0.25 * c
    yw = (cw, ccw, cw, ccw)
    # yaw scaled by the largest k in [0, 1] that keeps every rotor in range: the pair
    # that speeds up must stay below the top, the pair that slows down above the bottom
    s1, s2, s3, s4 = (base + x for x in rp)
    q = abs(ccw)
    ccw_up = c > 0.0
    up = ns.where(ccw_up, ns.maximum(s2, s4), ns.maximum(s1, s3))
    down = ns.where(ccw_up, ns.minimum(s1, s3), ns.minimum(s2, s4))
    q_safe = ns.where(q > 0.0, q, 1.0)
    k_yaw = ns.where(q > 0.0, ns.clip(ns.minimum((speed_sq_max - up) / q_safe, (down - speed_sq_min) / q_safe),
                                      0.0, 1.0), 1.0)
    out = tuple(ns.clip(base + x + k_yaw * y, speed_sq_min, speed_sq_max) for x, y in zip(rp, yw))
    return MixerOutput(out, attitude_saturated, k_yaw < 1.0)  # type: ignore[arg-type]


def esc_voltage(rotor_speed_cmd_radps, af_motor: tuple[float, float, float], gear_ratio,
                supply_voltage_v, health=1.0, ns=SCALAR):
    """ESC: the armature voltage that holds the commanded speed in steady state (Eq. 16 = 0),
    saturated to [0, supply_voltage_v] (what the battery can give now). ``health`` 0 is a
    failed motor or ESC: no voltage reaches it. The motor's own lag (Eq. 16) then shapes the
    response. Battery voltage and motor health are inputs, like the command."""
    v = steady_voltage_v(rotor_speed_cmd_radps * gear_ratio, *af_motor)
    return ns.clip(v, 0.0, supply_voltage_v) * health


# ---- one control step ------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Estimate:
    """What the controller sees (perfect state knowledge: the simulator has no sensors)."""

    x: float
    y: float
    z: float
    vx: float
    vy: float
    vz: float
    roll: float
    pitch: float
    yaw: float
    p: float
    q: float
    r: float


@dataclass(frozen=True, slots=True)
class Reference:
    """What a flight mode asks of the controller at one control step.

    Horizontal, per axis: a position (a number; NaN: none) held by the outer loop
    with the velocity as feed-forward, or a velocity alone; norm-limited to
    speed_max. Vertical: the paper's altitude reference z_ref (down) and its
    rate vz_ref. Yaw: angle and rate. Or explicit attitude (roll_ref and
    pitch_ref numbers, not NaN), bypassing Eqs. 25-28. ``thrust_fraction`` (not
    NaN, 0..1 of the maximum) replaces the altitude law's u1 (an offboard
    attitude setpoint's thrust), and a
    body rate reference p/q/r_ref (not NaN) replaces that axis' angle control by
    rate tracking through the same exact linearization. Every field is a float
    (or, for a swarm, an array of floats): no None, so one law serves both.
    """

    z_ref: float
    vz_ref: float = 0.0
    vel_n: float = 0.0
    vel_e: float = 0.0
    pos_n: float = math.nan
    pos_e: float = math.nan
    yaw_ref: float = 0.0
    yaw_rate_ref: float = 0.0
    speed_max: float = 12.0
    roll_ref: float = math.nan
    pitch_ref: float = math.nan
    thrust_fraction: float = math.nan
    p_ref: float = math.nan
    q_ref: float = math.nan
    r_ref: float = math.nan


@dataclass(frozen=True, slots=True)
class Gains:
    alt_kp: float
    alt_kd: float
    vel_k1: float
    vel_k2: float
    rp_kp: float
    rp_kd: float
    yaw_kp: float
    yaw_kd: float
    pos_p: float
    tilt_max: float

    @classmethod
    def from_params(cls, pv: ParamValues) -> Gains:
        rp_kp, rp_kd = pd_gains_from_poles(pv["MQ_RP_POLE1"], pv["MQ_RP_POLE2"])
        yaw_kp, yaw_kd = pd_gains_from_poles(pv["MQ_YAW_POLE1"], pv["MQ_YAW_POLE2"])
        return cls(
            alt_kp=pv["MQ_ALT_KP"], alt_kd=pv["MQ_ALT_KD"],
            vel_k1=pv["MQ_VEL_K1"], vel_k2=pv["MQ_VEL_K2"],
            rp_kp=rp_kp, rp_kd=rp_kd, yaw_kp=yaw_kp, yaw_kd=yaw_kd,
            pos_p=pv["MPC_XY_P"], tilt_max=pv.tilt_max_rad,
        )


@dataclass(frozen=True, slots=True)
class ControlOutput:
    u1_n: float
    u2_n: float
    u3_n: float
    u4_nm: float
    roll_d: float
    pitch_d: float
    rotor_speed_cmd_radps: tuple[float, float, float, float]
    attitude_saturated: bool
    yaw_saturated: bool


@dataclass(frozen=True, slots=True)
class ControlConstants:
    """What the chain needs of an airframe, precomputed (floats, or arrays for a swarm)."""

    mass_kg: float
    gravity_mps2: float
    thrust_max_n: float
    k_thrust: float
    k_drag: float
    speed_sq_idle: float
    speed_sq_max: float
    law: RotationalLaw

    @classmethod
    def from_airframe(cls, af: Airframe) -> ControlConstants:
        return cls(af.mass_kg, af.gravity_mps2, af.thrust_max_n, af.k_thrust_n_per_radps2,
                   af.k_drag_nm_per_radps2, af.speed_idle_radps ** 2, af.rotor_speed_max_radps ** 2,
                   RotationalLaw.from_airframe(af))


def control_step(est: Estimate, ref: Reference, g: Gains, k: ControlConstants,
                 euler_kinematics: bool = True, ns=SCALAR) -> ControlOutput:
    """One step of the whole chain: reference -> rotor speed commands. Pure."""
    m, grav = k.mass_kg, k.gravity_mps2
    # outer loop: position -> velocity
    vn, ve = position_to_velocity(ref.pos_n, ref.pos_e, est.x, est.y, g.pos_p,
                                  ref.vel_n, ref.vel_e, ref.speed_max, ns)
    # altitude (Eqs. 23-24), unless the reference gives the thrust
    u1 = altitude_thrust(est.z, est.vz, ref.z_ref, ref.vz_ref, est.roll, est.pitch,
                         g.alt_kp, g.alt_kd, m, grav, k.thrust_max_n, ns)
    u1 = ns.where(ns.isnan(ref.thrust_fraction), u1, ref.thrust_fraction * k.thrust_max_n)
    # desired attitude (Eqs. 25-28), unless the reference gives it
    roll_v, pitch_v = attitude_from_velocity_error(est.vx, est.vy, vn, ve, est.yaw, u1,
                                                   g.vel_k1, g.vel_k2, m, grav, g.tilt_max, ns)
    from_velocity = ns.isnan(ref.roll_ref) | ns.isnan(ref.pitch_ref)
    roll_d = ns.where(from_velocity, roll_v, ref.roll_ref)
    pitch_d = ns.where(from_velocity, pitch_v, ref.pitch_ref)
    # attitude (Eqs. 33-34); Euler rates for the PD
    if euler_kinematics:
        droll, dpitch, dyaw = euler_rates_from_body_rates(est.roll, est.pitch, est.p, est.q, est.r, ns)
    else:
        droll, dpitch, dyaw = est.p, est.q, est.r
    w1 = euler_accel_command(est.roll, droll, roll_d, 0.0, 0.0, g.rp_kp, g.rp_kd)
    w2 = euler_accel_command(est.pitch, dpitch, pitch_d, 0.0, 0.0, g.rp_kp, g.rp_kd)
    yaw_err = wrap_pi(est.yaw - ref.yaw_ref)
    w3 = euler_accel_command(yaw_err, dyaw, 0.0, ref.yaw_rate_ref, 0.0, g.yaw_kp, g.yaw_kd)
    u2, u3, u4 = linearizing_torques(k.law, est.roll, est.pitch, est.p, est.q, est.r,
                                     droll, dpitch, dyaw, w1, w2, w3, euler_kinematics, ns)
    # body rates: the same law at the rate level, omega_dot = kd (omega_ref - omega) per axis
    u2r, u3r, u4r = linearizing_torques(k.law, est.roll, est.pitch, est.p, est.q, est.r, droll, dpitch, dyaw,
                                        g.rp_kd * (ref.p_ref - est.p), g.rp_kd * (ref.q_ref - est.q),
                                        g.yaw_kd * (ref.r_ref - est.r), False, ns)
    u2 = ns.where(ns.isnan(ref.p_ref), u2, u2r)
    u3 = ns.where(ns.isnan(ref.q_ref), u3, u3r)
    u4 = ns.where(ns.isnan(ref.r_ref), u4, u4r)
    mixed = mix(u1, u2, u3, u4, k.k_thrust, k.k_drag, k.speed_sq_idle, k.speed_sq_max, ns)
    speeds = tuple(ns.sqrt(s) for s in mixed.rotor_speed_sq)
    return ControlOutput(u1, u2, u3, u4, roll_d, pitch_d, speeds,  # type: ignore[arg-type]
                         mixed.attitude_saturated, mixed.yaw_saturated)


class Controller:
    """The whole chain for one airframe. Holds only constants; ``step`` is pure."""

    def __init__(self, af: Airframe, *, euler_kinematics: bool = True) -> None:
        self.af = af
        self.constants = ControlConstants.from_airframe(af)
        self.law = self.constants.law
        self.euler_kinematics = euler_kinematics

    def step(self, est: Estimate, ref: Reference, g: Gains) -> ControlOutput:
        return control_step(est, ref, g, self.constants, self.euler_kinematics)
