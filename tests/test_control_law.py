"""The paper's control law: Eq. 33 coefficients, the decoupling structure, and
exact linearization against the paper's own reduced model."""

import math

import numpy as np
import pytest
import sympy as sp

from vehicle.airframe import DEFAULT_AIRFRAME as AF
from vehicle.control import Controller, Gains, Reference, RotationalLaw, linearizing_torques, pd_gains_from_poles
from vehicle.dynamics import ReducedInputs, ReducedState, reduced_derivative, rk4_step
from vehicle.params import ParameterStore
from vehicle.plant import PlantParams


def test_eq33_coefficients_reproduce_the_paper_from_table1():
    law = RotationalLaw.from_airframe(AF)
    got = [law.roll_coupling, law.roll_gain, law.pitch_coupling, law.pitch_gain, law.yaw_coupling, law.yaw_gain]
    assert [round(x, 4) for x in got] == [0.0530, 0.0513, -0.0517, 0.0500, -0.0004, 0.0309]


def test_law_at_hover_is_the_papers_numeric_law():
    """With Euler kinematics at roll = pitch = 0 the general law is Eq. 33 term for term."""
    law = RotationalLaw.from_airframe(AF)
    x2, x4, x6, w1, w2, w3 = 0.3, -0.2, 0.5, 1.1, -0.7, 0.4
    u2, u3, u4 = linearizing_torques(law, 0.0, 0.0, x2, x4, x6, x2, x4, x6, w1, w2, w3, euler_kinematics=False)
    assert u2 == pytest.approx(law.roll_coupling * x6 * x4 + law.roll_gain * w1, abs=1e-15)
    assert u3 == pytest.approx(law.pitch_coupling * x6 * x2 + law.pitch_gain * w2, abs=1e-15)
    assert u4 == pytest.approx(law.yaw_coupling * x2 * x4 + law.yaw_gain * w3, abs=1e-15)
    # and the kinematic generalization agrees with it at zero rates and level attitude
    g = linearizing_torques(law, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, w1, w2, w3, euler_kinematics=True)
    assert g == pytest.approx((law.roll_gain * w1, law.pitch_gain * w2, law.yaw_gain * w3), abs=1e-15)


def _symbolic_rotational_model():
    x = sp.symbols("x1:7")
    l_, jx, jy, jz = (sp.nsimplify(v) for v in (AF.arm_length_m, AF.inertia_x_kgm2, AF.inertia_y_kgm2, AF.inertia_z_kgm2))
    f = sp.Matrix([x[1], x[3] * x[5] * (jy - jz) / jx, x[3], x[1] * x[5] * (jz - jx) / jy, x[5], x[1] * x[3] * (jx - jy) / jz])
    g = [sp.Matrix([0, l_ / jx, 0, 0, 0, 0]), sp.Matrix([0, 0, 0, l_ / jy, 0, 0]), sp.Matrix([0, 0, 0, 0, 0, 1 / jz])]
    h = [x[0], x[2], x[4]]
    return sp.Matrix(x), f, g, h, (l_, jx, jy, jz)


def _lie(fun, field, x):
    return (sp.Matrix([fun]).jacobian(x) * field)[0]


def test_decoupling_matrix_and_relative_degrees_from_lie_derivatives():
    x, f, g, h, (l_, jx, jy, jz) = _symbolic_rotational_model()
    degrees = []
    E = sp.zeros(3, 3)
    for i, hi in enumerate(h):
        lf = hi
        for r in range(1, 4):
            lg = [sp.simplify(_lie(lf, gj, x)) for gj in g]
            if any(v != 0 for v in lg):
                degrees.append(r)
                for j in range(3):
                    E[i, j] = lg[j]
                break
            lf = _lie(lf, f, x)
    assert degrees == [2, 2, 2]
    assert sum(degrees) == 6               # = system order: no internal dynamics
    assert E == sp.diag(l_ / jx, l_ / jy, 1 / jz)
    assert E.det() != 0
    law = RotationalLaw.from_airframe(AF)
    np.testing.assert_allclose(np.array(E, dtype=float), np.array(law.decoupling_matrix()), rtol=1e-12)


def test_controllability_matrix_has_full_rank():
    x, f, g, h, _ = _symbolic_rotational_model()

    def bracket(a, b):   # [a, b] = (db/dx) a - (da/dx) b
        return b.jacobian(x) * a - a.jacobian(x) * b

    cols = list(g) + [bracket(f, gi) for gi in g]
    C = sp.Matrix.hstack(*cols).subs({xi: 0 for xi in x})
    assert C.rank() == 6


def _analytic(e0, de0, p1, p2, t):
    """Solution of e'' - (p1 + p2) e' + p1 p2 e = 0 (poles p1, p2)."""
    if p1 == p2:
        return (e0 + (de0 - p1 * e0) * t) * math.exp(p1 * t)
    a = (de0 - p2 * e0) / (p1 - p2)
    b = e0 - a
    return a * math.exp(p1 * t) + b * math.exp(p2 * t)


@pytest.mark.parametrize("poles", [(-8.0, -8.0), (-3.0, -6.0)])
def test_exact_linearization_on_the_reduced_model(poles):
    """Control law inside the integrator: each angle follows the designed response."""
    ps = ParameterStore({"MQ_RP_POLE1": poles[0], "MQ_RP_POLE2": poles[1],
                         "MQ_YAW_POLE1": poles[0], "MQ_YAW_POLE2": poles[1]})
    gains = Gains.from_params(ps.values())
    ctrl = Controller(AF, euler_kinematics=False)
    P = PlantParams.from_airframe(AF, body_drag=False)
    ref = Reference(z_ref=1.0, roll_ref=0.0, pitch_ref=0.0, yaw_ref=0.0)
    from vehicle.control import Estimate

    def closed_loop(s, _u, P):
        est = Estimate(s[0], s[1], s[2], s[3], s[4], s[5], s[6], s[8], s[10], s[7], s[9], s[11])
        out = ctrl.step(est, ref, gains)
        return reduced_derivative(s, ReducedInputs(out.u1_n, out.u2_n, out.u3_n, out.u4_nm), P)

    # the paper's initial conditions, plus a yaw offset so the third channel is exercised
    s = list(ReducedState(0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.5, 0.5, 0.5, 0.5, 0.2, -0.1))
    h = 1e-3
    worst = 0.0
    for k in range(1, 5001):
        s = rk4_step(closed_loop, s, None, P, h)
        t = k * h
        for angle_i, rate_i in ((6, 7), (8, 9), (10, 11)):
            e0 = (0.5, 0.5, 0.2)[(angle_i - 6) // 2]
            de0 = (0.5, 0.5, -0.1)[(angle_i - 6) // 2]
            worst = max(worst, abs(s[angle_i] - _analytic(e0, de0, poles[0], poles[1], t)))
    assert worst < 1e-6, worst


def test_sampled_controller_error_is_of_the_order_of_the_sampling(capsys):
    """Controller at 250 Hz with zero-order hold: not exact, but close; the figure is reported."""
    from vehicle.dynamics import ReducedInputs
    from vehicle.plant import ReducedPlant

    gains = Gains.from_params(ParameterStore().values())
    ctrl = Controller(AF, euler_kinematics=False)
    plant = ReducedPlant.from_euler(AF, dt_s=1e-3, position_ned=(0.0, 0.0, 1.0), euler=(0.5, 0.5, 0.0),
                                    euler_rates=(0.5, 0.5, 0.0))
    ref = Reference(z_ref=1.0, roll_ref=0.0, pitch_ref=0.0, yaw_ref=0.0)
    worst = 0.0
    for k in range(5000):
        if k % 4 == 0:
            out = ctrl.step(plant.estimate(), ref, gains)
            inputs = ReducedInputs(out.u1_n, out.u2_n, out.u3_n, out.u4_nm)
        plant.step(inputs)
        worst = max(worst, abs(plant.estimate().roll - _analytic(0.5, 0.5, -8.0, -8.0, (k + 1) * 1e-3)))
    with capsys.disabled():
        print(f"\n  sampled (250 Hz, ZOH) roll error vs the designed response: {worst:.2e} rad")
    assert 1e-9 < worst < 2e-2       # not exact (sampling), but of the order of h * rate


def test_pd_gains_from_poles():
    assert pd_gains_from_poles(-8.0, -8.0) == (64.0, 16.0)
    kp, kd = pd_gains_from_poles(-2.0, -5.0)
    assert np.roots([1, kd, kp]).tolist() == pytest.approx([-5.0, -2.0])
    with pytest.raises(ValueError):
        pd_gains_from_poles(1.0, -1.0)
