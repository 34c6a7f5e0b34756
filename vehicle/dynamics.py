"""Plant equations: the full Newton-Euler quadrotor and the paper's reduced model.

Both are pure functions ``f(state, inputs, params) -> state derivative`` built
only from ``+ - * /``, ``abs`` and ``** 0.5``, so the very same code runs on
plain Python floats (one vehicle, fastest) and on numpy arrays (many vehicles,
one array per state variable: structure of arrays). Non-smooth parts (ground
contact) go through the tiny math namespace of :mod:`vehicle.mathns`.

The state layout is defined once, by :class:`PlantState`'s field order;
:class:`PlantIndex` names its positions and slices for code that works on
the plain lists of the hot path.

Frames (DESIGN.md): world = local NED, body = FRD, q_wxyz rotates body to
world, thrust along -z_body. Motors 1 front, 2 right, 3 rear, 4 left; 1 and 3
spin clockwise seen from above.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np

from vehicle.airframe import Airframe
from vehicle.mathns import ARRAY, SCALAR  # noqa: F401  (ARRAY: for callers stepping batches)


class PlantState(NamedTuple):
    """Full plant state: 17 values (floats, or equal-length arrays for a swarm)."""

    x_n_m: Any       # position, local NED
    y_e_m: Any
    z_d_m: Any
    vx_n_mps: Any    # velocity, local NED
    vy_e_mps: Any
    vz_d_mps: Any
    qw: Any          # attitude, unit quaternion body FRD -> world NED
    qx: Any
    qy: Any
    qz: Any
    p_radps: Any     # body rates FRD
    q_radps: Any
    r_radps: Any
    w1_radps: Any    # motor shaft speeds, motors 1..4
    w2_radps: Any
    w3_radps: Any
    w4_radps: Any


_FIELD = {name: i for i, name in enumerate(PlantState._fields)}


class PlantIndex:
    """Named positions in a full-plant state sequence (from PlantState's field order)."""

    Z = _FIELD["z_d_m"]
    VZ = _FIELD["vz_d_mps"]
    POSITION = slice(_FIELD["x_n_m"], _FIELD["z_d_m"] + 1)
    VELOCITY = slice(_FIELD["vx_n_mps"], _FIELD["vz_d_mps"] + 1)
    QUATERNION = slice(_FIELD["qw"], _FIELD["qz"] + 1)
    BODY_RATES = slice(_FIELD["p_radps"], _FIELD["r_radps"] + 1)
    MOTOR_SPEEDS = slice(_FIELD["w1_radps"], _FIELD["w4_radps"] + 1)
    SIZE = len(PlantState._fields)


class PlantInputs(NamedTuple):
    """Held constant over one integration step."""

    v1_v: Any        # armature voltages (Eq. 16), already saturated by the ESC
    v2_v: Any
    v3_v: Any
    v4_v: Any
    wind_n_mps: Any  # wind in NED (only seen through body drag)
    wind_e_mps: Any
    wind_d_mps: Any


class ReducedState(NamedTuple):
    """The paper's reduced model state (Eqs. 17-22): Euler angles and their rates."""

    x_n_m: Any
    y_e_m: Any
    z_d_m: Any
    vx_n_mps: Any
    vy_e_mps: Any
    vz_d_mps: Any
    phi_rad: Any
    phi_dot_radps: Any
    theta_rad: Any
    theta_dot_radps: Any
    psi_rad: Any
    psi_dot_radps: Any


class ReducedInputs(NamedTuple):
    """Ideal actuators: the paper's u1 (N), u2, u3 (N, at arm l) and u4 (N m)."""

    u1_n: Any
    u2_n: Any
    u3_n: Any
    u4_nm: Any


class PlantParams(NamedTuple):
    """Constants of the equations, precomputed once from an Airframe. A NamedTuple,
    like the state and the inputs, so a compiler (numba, for a fleet) can take
    the equations as they are."""

    inv_mass: float
    gravity: float
    k_thrust: float          # N/(rad/s)^2 on propeller speed
    k_drag: float            # N m/(rad/s)^2
    arm_m: float
    jx: float
    jy: float
    jz: float
    inv_gear: float          # propeller speed = motor speed / gear ratio
    motor_a: float           # Eq. 16: w_dot = -a w - b w^2 + c V
    motor_b: float
    motor_c: float
    drag_x: float            # Eq. 6 body drag coefficients, N/(m/s)^2
    drag_y: float
    drag_z: float
    body_drag: bool
    # products used on the hot path, precomputed
    arm_k_thrust: float      # l K_T
    ex: float                # (Jy - Jz) / Jx
    ey: float                # (Jz - Jx) / Jy
    ez: float                # (Jx - Jy) / Jz
    inv_jx: float
    inv_jy: float
    inv_jz: float

    @classmethod
    def from_airframe(cls, af: Airframe, *, body_drag: bool = True) -> PlantParams:
        a, b, c = af.motor_coefficients
        jx, jy, jz = af.inertia_x_kgm2, af.inertia_y_kgm2, af.inertia_z_kgm2
        return cls(
            inv_mass=1.0 / af.mass_kg,
            gravity=af.gravity_mps2,
            k_thrust=af.k_thrust_n_per_radps2,
            k_drag=af.k_drag_nm_per_radps2,
            arm_m=af.arm_length_m,
            jx=af.inertia_x_kgm2,
            jy=af.inertia_y_kgm2,
            jz=af.inertia_z_kgm2,
            inv_gear=1.0 / af.gear_ratio,
            motor_a=a,
            motor_b=b,
            motor_c=c,
            drag_x=af.c_x_n_per_mps2,
            drag_y=af.c_y_n_per_mps2,
            drag_z=af.c_z_n_per_mps2,
            body_drag=body_drag and (af.c_x_n_per_mps2 > 0 or af.c_y_n_per_mps2 > 0 or af.c_z_n_per_mps2 > 0),
            arm_k_thrust=af.arm_length_m * af.k_thrust_n_per_radps2,
            ex=(jy - jz) / jx,
            ey=(jz - jx) / jy,
            ez=(jx - jy) / jz,
            inv_jx=1.0 / jx,
            inv_jy=1.0 / jy,
            inv_jz=1.0 / jz,
        )


def plant_derivative(s: PlantState, u: PlantInputs, P: PlantParams) -> tuple:
    """d/dt of the full plant (Eqs. 2-4, 6, 16 in NED/FRD form). Pure.

    Translational dynamics in the world frame, m a = m g e3 - T R e3 + R f_drag:
    the inertial-frame form of Eq. 4's first row (its omega x m v term is the
    transport term of writing the same law in body axes). Rotational dynamics
    are Eq. 4's second row (Euler's equations, = Eq. 12 with body rates).
    """
    (_, _, _, vx, vy, vz, qw, qx, qy, qz, p, q, r, w1, w2, w3, w4) = s
    v1, v2, v3, v4, wind_n, wind_e, wind_d = u
    # rotor squared speeds (propeller side of the gearbox)
    g_ = P.inv_gear
    o1 = w1 * g_
    o2 = w2 * g_
    o3 = w3 * g_
    o4 = w4 * g_
    s1 = o1 * o1
    s2 = o2 * o2
    s3 = o3 * o3
    s4 = o4 * o4
    thrust, tau_x, tau_y, tau_z = rotor_wrench(s1, s2, s3, s4, P.k_thrust, P.arm_k_thrust, P.k_drag)

    # third column of R (body z axis in world), and the rest only if drag is on
    r02 = 2.0 * (qx * qz + qw * qy)
    r12 = 2.0 * (qy * qz - qw * qx)
    r22 = 1.0 - 2.0 * (qx * qx + qy * qy)
    im = P.inv_mass
    ax = -thrust * r02 * im
    ay = -thrust * r12 * im
    az = P.gravity - thrust * r22 * im
    if P.body_drag:
        r00 = 1.0 - 2.0 * (qy * qy + qz * qz)
        r01 = 2.0 * (qx * qy - qw * qz)
        r10 = 2.0 * (qx * qy + qw * qz)
        r11 = 1.0 - 2.0 * (qx * qx + qz * qz)
        r20 = 2.0 * (qx * qz - qw * qy)
        r21 = 2.0 * (qy * qz + qw * qx)
        # air-relative velocity in body axes: R^T (v - wind)
        ux = vx - wind_n
        uy = vy - wind_e
        uz = vz - wind_d
        bx = r00 * ux + r10 * uy + r20 * uz
        by = r01 * ux + r11 * uy + r21 * uz
        bz = r02 * ux + r12 * uy + r22 * uz
        fx = -P.drag_x * bx * abs(bx)
        fy = -P.drag_y * by * abs(by)
        fz = -P.drag_z * bz * abs(bz)
        ax = ax + (r00 * fx + r01 * fy + r02 * fz) * im
        ay = ay + (r10 * fx + r11 * fy + r12 * fz) * im
        az = az + (r20 * fx + r21 * fy + r22 * fz) * im

    dp = P.ex * q * r + tau_x * P.inv_jx
    dq = P.ey * p * r + tau_y * P.inv_jy
    dr = P.ez * p * q + tau_z * P.inv_jz

    dqw = -0.5 * (qx * p + qy * q + qz * r)
    dqx = 0.5 * (qw * p + qy * r - qz * q)
    dqy = 0.5 * (qw * q + qz * p - qx * r)
    dqz = 0.5 * (qw * r + qx * q - qy * p)

    a, b, c = P.motor_a, P.motor_b, P.motor_c
    dw1 = c * v1 - (a + b * w1) * w1                 # Eq. 16
    dw2 = c * v2 - (a + b * w2) * w2
    dw3 = c * v3 - (a + b * w3) * w3
    dw4 = c * v4 - (a + b * w4) * w4
    return (vx, vy, vz, ax, ay, az, dqw, dqx, dqy, dqz, dp, dq, dr, dw1, dw2, dw3, dw4)


def rotor_wrench(s1, s2, s3, s4, k_thrust: float, arm_k_thrust: float, k_drag: float):
    """u = M Omega^2 (Eqs. 2-3 and the paper's input definitions) from squared rotor
    speeds: (u1, l u2, l u3, u4) = thrust (N), roll, pitch and yaw torques (N m)."""
    return (
        k_thrust * (s1 + s2 + s3 + s4),               # u1, Eq. 2 summed
        arm_k_thrust * (s4 - s2),                     # l u2
        arm_k_thrust * (s1 - s3),                     # l u3
        k_drag * (s2 + s4 - s1 - s3),                 # u4 (Eq. 3 reaction torques)
    )


def reduced_derivative(s: ReducedState, u: ReducedInputs, P: PlantParams) -> tuple:
    """The paper's Eqs. 17-22 with ideal actuators, sign-corrected for NED.

    The paper's Eqs. 17-18 drop the minus sign of its own Eq. 7 (thrust along
    -z_body); here a nose-down (negative) pitch accelerates north.
    """
    (_, _, _, vx, vy, vz, phi, dphi, theta, dtheta, psi, dpsi) = s
    sphi, cphi = _sin(phi), _cos(phi)
    sth, cth = _sin(theta), _cos(theta)
    spsi, cpsi = _sin(psi), _cos(psi)
    k = u.u1_n * P.inv_mass
    ax = -(cpsi * sth * cphi + spsi * sphi) * k       # Eq. 17, sign-corrected
    ay = -(spsi * sth * cphi - cpsi * sphi) * k       # Eq. 18, sign-corrected
    az = P.gravity - cphi * cth * k                   # Eq. 19
    jx, jy, jz, l_ = P.jx, P.jy, P.jz, P.arm_m
    ddphi = dtheta * dpsi * (jy - jz) / jx + l_ * u.u2_n / jx      # Eq. 20
    ddtheta = dphi * dpsi * (jz - jx) / jy + l_ * u.u3_n / jy      # Eq. 21
    ddpsi = dphi * dtheta * (jx - jy) / jz + u.u4_nm / jz          # Eq. 22
    return (vx, vy, vz, ax, ay, az, dphi, ddphi, dtheta, ddtheta, dpsi, ddpsi)


def _sin(x):
    return np.sin(x) if isinstance(x, np.ndarray) else math.sin(x)


def _cos(x):
    return np.cos(x) if isinstance(x, np.ndarray) else math.cos(x)


def rk4_step(f, s, u, P, h: float) -> list:
    """One classical Runge-Kutta step of size h with inputs held (zero-order hold).

    States are sequences (lists on the hot path: list comprehensions are the
    cheapest way to combine 17 floats in CPython); each element may be an array.
    """
    h2 = 0.5 * h
    k1 = f(s, u, P)
    k2 = f([x + h2 * k for x, k in zip(s, k1)], u, P)
    k3 = f([x + h2 * k for x, k in zip(s, k2)], u, P)
    k4 = f([x + h * k for x, k in zip(s, k3)], u, P)
    h6 = h / 6.0
    return [x + h6 * (a + 2.0 * (b + c) + d) for x, a, b, c, d in zip(s, k1, k2, k3, k4)]


# ---- non-smooth parts, written against a tiny math namespace ------------------


def normalize_quaternion(s, ns=SCALAR) -> list:
    """Project the attitude back onto the unit sphere after a step."""
    Q = PlantIndex.QUATERNION
    qw, qx, qy, qz = s[Q]
    inv = 1.0 / ns.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    s = s if isinstance(s, list) else list(s)      # rk4_step returns a fresh list: edit it in place
    s[Q] = qw * inv, qx * inv, qy * inv, qz * inv
    return s


def in_ground_contact(z_d_m: float, vz_d_mps: float) -> bool:
    """At or below the ground (NED z >= 0) and not climbing away: the ground holds it."""
    return z_d_m >= 0.0 and vz_d_mps >= 0.0


def ground_contact(s, ns=SCALAR) -> list:
    """The ground at z = 0 (NED) is rigid and inelastic with friction.

    A vehicle at or below the ground that is not climbing away rests on it:
    z = 0, no velocity, level attitude with its heading kept, no body rates.
    Returns the state unchanged when airborne.
    """
    I = PlantIndex
    z, vz = s[I.Z], s[I.VZ]
    if ns is SCALAR:
        if not in_ground_contact(z, vz):
            return s
        contact = True
    else:
        contact = (z >= 0.0) & (vz >= 0.0)      # in_ground_contact, elementwise
    qw, qx, qy, qz = s[I.QUATERNION]
    x, y, _ = s[I.POSITION]
    vx, vy, _ = s[I.VELOCITY]
    p, q, r = s[I.BODY_RATES]
    # heading-only quaternion with the same yaw: normalize (qw, 0, 0, qz) of the
    # swing-twist decomposition about world z
    n = ns.sqrt(qw * qw + qz * qz)
    n = ns.where(n > 1e-12, n, 1.0)
    yw, yz = qw / n, qz / n
    w = ns.where
    # the order of PlantState: position, velocity, quaternion, body rates, motors
    return [
        x, y, w(contact, 0.0, z),
        w(contact, 0.0, vx), w(contact, 0.0, vy), w(contact, 0.0, vz),
        w(contact, yw, qw), w(contact, 0.0, qx), w(contact, 0.0, qy), w(contact, yz, qz),
        w(contact, 0.0, p), w(contact, 0.0, q), w(contact, 0.0, r),
    ] + list(s[I.MOTOR_SPEEDS])


# ---- attitude conversions (one place) -----------------------------------------


def euler_from_quaternion(qw, qx, qy, qz, ns=SCALAR) -> tuple:
    """ZYX Euler (roll, pitch, yaw) of R = Rz(yaw) Ry(pitch) Rx(roll) (paper Eq. 8)."""
    roll = ns.atan2(2.0 * (qw * qx + qy * qz), 1.0 - 2.0 * (qx * qx + qy * qy))
    pitch = ns.asin(ns.clip(2.0 * (qw * qy - qz * qx), -1.0, 1.0))
    yaw = ns.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
    return roll, pitch, yaw


def quaternion_from_euler(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    cr, sr = math.cos(0.5 * roll), math.sin(0.5 * roll)
    cp, sp = math.cos(0.5 * pitch), math.sin(0.5 * pitch)
    cy, sy = math.cos(0.5 * yaw), math.sin(0.5 * yaw)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


def body_rates_from_euler_rates(roll, pitch, droll, dpitch, dyaw) -> tuple[float, float, float]:
    """omega_frd = W(roll, pitch)^-1 * euler_dot for ZYX Euler angles."""
    sr, cr = math.sin(roll), math.cos(roll)
    sp, cp = math.sin(pitch), math.cos(pitch)
    return (droll - sp * dyaw, cr * dpitch + sr * cp * dyaw, -sr * dpitch + cr * cp * dyaw)


def euler_rates_from_body_rates(roll, pitch, p, q, r, ns=SCALAR) -> tuple:
    """euler_dot = W(roll, pitch) omega_frd for ZYX Euler angles (singular at pitch = +-90 deg)."""
    sr, cr = ns.sin(roll), ns.cos(roll)
    dyaw = (sr * q + cr * r) / ns.cos(pitch)
    return p + ns.sin(pitch) * dyaw, cr * q - sr * r, dyaw


def hover_state(af: Airframe, *, z_d_m: float = 0.0, yaw: float = 0.0) -> PlantState:
    """At rest at a height, rotors at the trim speed (motor-shaft units)."""
    qw, qx, qy, qz = quaternion_from_euler(0.0, 0.0, yaw)
    w = af.hover_speed_radps * af.gear_ratio
    return PlantState(0.0, 0.0, z_d_m, 0.0, 0.0, 0.0, qw, qx, qy, qz, 0.0, 0.0, 0.0, w, w, w, w)
