"""The paper's sequential nonlinear controller, as small pure functions.

Chain (one control step): reference -> position hold (outer P loop) ->
velocity error -> desired roll/pitch (Eqs. 25-28, sign-corrected, tilt
limited) -> altitude by feedback linearization + PD (Eqs. 23-24) -> attitude
by exact feedback linearization (Eq. 33) with pole placement on the decoupled
double integrators (Eq. 34) -> mixer (inverse of the input map, saturation
with thrust and roll/pitch ahead of yaw) -> ESC (propeller speed -> voltage).

Sign conventions (DESIGN.md): NED world, FRD body, thrust along -z_body.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from vehicle.airframe import Airframe
from vehicle.dynamics import euler_rates_from_body_rates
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
                        euler_kinematics: bool = True) -> tuple[float, float, float]:
    """(u2, u3, u4) of Eq. 33 making the Euler angles obey (roll, pitch, yaw)'' = w.

    With ``euler_kinematics=False`` (the paper's reduced model, where p, q, r
    *are* the Euler rates) this is Eq. 33 exactly. On the full plant the body
    rates and Euler rates differ by W(roll, pitch); the same law is applied to
    the body angular acceleration that realizes w:
    omega_dot_d = W^-1 w + d/dt(W^-1) euler_dot. At hover W = I and the two agree.
    """
    if euler_kinematics:
        sr, cr = math.sin(roll), math.cos(roll)
        sp, cp = math.sin(pitch), math.cos(pitch)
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
                    kp: float, kd: float, mass: float, gravity: float, thrust_max: float) -> float:
    """u1 of Eq. 23 with the PD of Eq. 24, z down (NED), saturated to [0, thrust_max].

    v = Kd (z' - z'_ref) + Kp (z - z_ref); u1 = (m g + v) / (cos roll cos pitch), so
    z'' = g - cos roll cos pitch u1 / m = -v / m. With z'_ref = 0 this is Eq. 24.
    """
    v = kd * (vz - vz_ref) + kp * (z - z_ref)
    tilt = math.cos(roll) * math.cos(pitch)
    tilt = tilt if tilt > 0.2 else 0.2          # Eq. 23 needs cos roll cos pitch != 0
    u1 = (mass * gravity + v) / tilt
    return 0.0 if u1 < 0.0 else (thrust_max if u1 > thrust_max else u1)


# ---- Eqs. 25-28: velocity error -> desired roll/pitch --------------------------


def attitude_from_velocity_error(vx: float, vy: float, vx_ref: float, vy_ref: float, yaw: float,
                                 u1: float, k1: float, k2: float, mass: float, gravity: float,
                                 tilt_max: float) -> tuple[float, float]:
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
    a_max = gravity * math.tan(tilt_max)
    a = math.hypot(ax, ay)
    if a > a_max:
        ax *= a_max / a
        ay *= a_max / a
    u1 = u1 if u1 > 1e-6 else 1e-6
    sx = mass * ax / u1
    sy = mass * ay / u1
    sy_, cy_ = math.sin(yaw), math.cos(yaw)
    roll_d = math.asin(_clip(sy * cy_ - sx * sy_, -1.0, 1.0))
    pitch_d = math.asin(_clip(-(sx * cy_ + sy * sy_) / math.cos(roll_d), -1.0, 1.0))
    return _clip(roll_d, -tilt_max, tilt_max), _clip(pitch_d, -tilt_max, tilt_max)


def position_to_velocity(pos_n: float | None, pos_e: float | None, x: float, y: float, gain: float,
                         v_ff_n: float, v_ff_e: float, speed_max: float) -> tuple[float, float]:
    """Outer position-hold loop, per axis: P on the error plus feed-forward; an axis
    with no position target passes its velocity through. Norm-limited to speed_max."""
    vn = v_ff_n if pos_n is None else v_ff_n + gain * (pos_n - x)
    ve = v_ff_e if pos_e is None else v_ff_e + gain * (pos_e - y)
    v = math.hypot(vn, ve)
    if v > speed_max:
        vn *= speed_max / v
        ve *= speed_max / v
    return vn, ve


def wrap_pi(angle: float) -> float:
    """Angle in [-pi, pi)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def _clip(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else (hi if x > hi else x)


# ---- mixer and ESC -------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class MixerOutput:
    rotor_speed_sq: tuple[float, float, float, float]    # Omega_i^2, (rad/s)^2
    attitude_saturated: bool                             # roll/pitch had to be scaled
    yaw_saturated: bool                                  # yaw could not be met in full


def mix(u1: float, u2: float, u3: float, u4: float, k_thrust: float, k_drag: float,
        speed_sq_min: float, speed_sq_max: float) -> MixerOutput:
    """Invert u = M Omega^2 (the paper's input definitions) with prioritized saturation.

    Roll/pitch first (scaled down only if their spread alone does not fit), then
    collective thrust (shifted to fit), then yaw (scaled by the largest factor in
    [0, 1] that keeps every rotor in range), so yaw is what gives way.
    """
    t = u1 / k_thrust
    a = u2 / k_thrust
    b = u3 / k_thrust
    c = u4 / k_drag
    # roll/pitch parts per motor (1 front, 2 right, 3 rear, 4 left)
    rp = (0.5 * b, -0.5 * a, -0.5 * b, 0.5 * a)
    span = speed_sq_max - speed_sq_min
    rp_spread = max(rp) - min(rp)
    attitude_saturated = rp_spread > span
    if attitude_saturated:
        k = span / rp_spread
        rp = tuple(x * k for x in rp)
    base = 0.25 * t
    lo = base + min(rp)
    hi = base + max(rp)
    if hi > speed_sq_max:
        base -= hi - speed_sq_max
    elif lo < speed_sq_min:
        base += speed_sq_min - lo
    # yaw parts: 1 and 3 clockwise (negative yaw torque), 2 and 4 counter-clockwise
    yw = (-0.25 * c, 0.25 * c, -0.25 * c, 0.25 * c)
    k_yaw = 1.0
    for x, y in zip(rp, yw):
        s = base + x
        if y > 0.0 and s + y > speed_sq_max:
            k_yaw = min(k_yaw, max(0.0, (speed_sq_max - s) / y))
        elif y < 0.0 and s + y < speed_sq_min:
            k_yaw = min(k_yaw, max(0.0, (speed_sq_min - s) / y))
    out = tuple(_clip(base + x + k_yaw * y, speed_sq_min, speed_sq_max) for x, y in zip(rp, yw))
    return MixerOutput(out, attitude_saturated, k_yaw < 1.0)  # type: ignore[arg-type]


def esc_voltage(rotor_speed_cmd_radps: float, af_motor: tuple[float, float, float], gear_ratio: float,
                voltage_max: float) -> float:
    """ESC: the armature voltage that holds the commanded speed in steady state (Eq. 16 = 0),
    saturated to [0, voltage_max]. The motor's own lag (Eq. 16) then shapes the response."""
    a, b, c = af_motor
    w = rotor_speed_cmd_radps * gear_ratio
    v = (a * w + b * w * w) / c
    return 0.0 if v < 0.0 else (voltage_max if v > voltage_max else v)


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

    Horizontal, per axis: a position (not None) held by the outer loop with the
    velocity as feed-forward, or a velocity alone; norm-limited to speed_max. Vertical: the paper's
    altitude reference z_ref (down) and its rate vz_ref. Yaw: angle and rate.
    Or explicit attitude (roll_ref/pitch_ref not None), bypassing Eqs. 25-28.
    """

    z_ref: float
    vz_ref: float = 0.0
    vel_n: float = 0.0
    vel_e: float = 0.0
    pos_n: float | None = None
    pos_e: float | None = None
    yaw_ref: float = 0.0
    yaw_rate_ref: float = 0.0
    speed_max: float = 12.0
    roll_ref: float | None = None
    pitch_ref: float | None = None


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


class Controller:
    """The whole chain for one airframe. Holds only constants; ``step`` is pure."""

    def __init__(self, af: Airframe, *, euler_kinematics: bool = True) -> None:
        self.af = af
        self.law = RotationalLaw.from_airframe(af)
        self.euler_kinematics = euler_kinematics
        self.speed_sq_max = af.rotor_speed_max_radps ** 2
        self.speed_sq_idle = af.speed_idle_radps ** 2

    def step(self, est: Estimate, ref: Reference, g: Gains) -> ControlOutput:
        af = self.af
        m, grav = af.mass_kg, af.gravity_mps2
        # outer loop: position -> velocity
        vn, ve = position_to_velocity(ref.pos_n, ref.pos_e, est.x, est.y, g.pos_p,
                                      ref.vel_n, ref.vel_e, ref.speed_max)
        # altitude (Eqs. 23-24)
        u1 = altitude_thrust(est.z, est.vz, ref.z_ref, ref.vz_ref, est.roll, est.pitch,
                             g.alt_kp, g.alt_kd, m, grav, af.thrust_max_n)
        # desired attitude (Eqs. 25-28)
        if ref.roll_ref is not None and ref.pitch_ref is not None:
            roll_d, pitch_d = ref.roll_ref, ref.pitch_ref
        else:
            roll_d, pitch_d = attitude_from_velocity_error(est.vx, est.vy, vn, ve, est.yaw, u1,
                                                           g.vel_k1, g.vel_k2, m, grav, g.tilt_max)
        # attitude (Eqs. 33-34); Euler rates for the PD
        if self.euler_kinematics:
            droll, dpitch, dyaw = euler_rates_from_body_rates(est.roll, est.pitch, est.p, est.q, est.r)
        else:
            droll, dpitch, dyaw = est.p, est.q, est.r
        w1 = euler_accel_command(est.roll, droll, roll_d, 0.0, 0.0, g.rp_kp, g.rp_kd)
        w2 = euler_accel_command(est.pitch, dpitch, pitch_d, 0.0, 0.0, g.rp_kp, g.rp_kd)
        yaw_err = wrap_pi(est.yaw - ref.yaw_ref)
        w3 = euler_accel_command(yaw_err, dyaw, 0.0, ref.yaw_rate_ref, 0.0, g.yaw_kp, g.yaw_kd)
        u2, u3, u4 = linearizing_torques(self.law, est.roll, est.pitch, est.p, est.q, est.r,
                                         droll, dpitch, dyaw, w1, w2, w3, self.euler_kinematics)
        mixed = mix(u1, u2, u3, u4, af.k_thrust_n_per_radps2, af.k_drag_nm_per_radps2,
                    self.speed_sq_idle, self.speed_sq_max)
        speeds = tuple(math.sqrt(s) for s in mixed.rotor_speed_sq)
        return ControlOutput(u1, u2, u3, u4, roll_d, pitch_d, speeds,  # type: ignore[arg-type]
                             mixed.attitude_saturated, mixed.yaw_saturated)
