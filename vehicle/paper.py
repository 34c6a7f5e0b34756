"""The paper's simulation, rerun: stabilize at hover from a tilted, rotating start.

Initial conditions (paper, "Simulation results"): roll = pitch = 0.5 rad,
roll rate = pitch rate = 0.5 rad/s, z = 1 m (the paper's z, positive down, so
NED z = 1), all else zero. References: z_d = 1, x_dot_d = y_dot_d = 0, psi_d = 0.
The paper has no ground plane, so this free-flight run has none either.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from vehicle.airframe import DEFAULT_AIRFRAME, Airframe
from vehicle.control import Controller, Gains, Reference
from vehicle.params import ParameterStore
from vehicle.dynamics import ReducedInputs
from vehicle.plant import FullPlant, PlantModel, ReducedPlant, esc_inputs

CSV_COLUMNS = ("t", "roll", "pitch", "yaw", "x", "y", "z", "vx", "vy", "vz", "u1", "u2", "u3", "u4",
               "omega1", "omega2", "omega3", "omega4", "roll_d", "pitch_d")


@dataclass(frozen=True, slots=True)
class PaperScenario:
    roll0_rad: float = 0.5
    pitch0_rad: float = 0.5
    roll_rate0_radps: float = 0.5
    pitch_rate0_radps: float = 0.5
    z0_m: float = 1.0
    z_ref_m: float = 1.0
    duration_s: float = 6.0
    physics_rate_hz: float = 1000.0
    control_rate_hz: float = 250.0


def run_paper(model: PlantModel = PlantModel.FULL, af: Airframe = DEFAULT_AIRFRAME,
              scenario: PaperScenario = PaperScenario(), params: ParameterStore | None = None,
              sample_every: int = 10) -> list[tuple[float, ...]]:
    """Simulate the scenario; return rows of CSV_COLUMNS (SI units, radians, NED).

    u1..u4 are what acts on the vehicle: the controller's commands for the
    reduced model, the rotors' actual thrust and torques (u2, u3 in N at the
    arm, u4 in N m, as in the paper) for the full plant.
    """
    sc = scenario
    dt = 1.0 / sc.physics_rate_hz
    ratio = round(sc.physics_rate_hz / sc.control_rate_hz)
    gains = Gains.from_params((params or ParameterStore()).values())
    init = dict(position_ned=(0.0, 0.0, sc.z0_m), euler=(sc.roll0_rad, sc.pitch0_rad, 0.0),
                euler_rates=(sc.roll_rate0_radps, sc.pitch_rate0_radps, 0.0))
    reduced = model is PlantModel.REDUCED
    if reduced:
        plant: FullPlant | ReducedPlant = ReducedPlant.from_euler(af, dt_s=dt, **init)
    else:
        plant = FullPlant.from_euler(af, dt_s=dt, ideal_actuators=model is PlantModel.IDEAL_ACTUATORS,
                                     ground=False, **init)
    ctrl = Controller(af, euler_kinematics=not reduced)
    ref = Reference(z_ref=sc.z_ref_m, vel_n=0.0, vel_e=0.0, yaw_ref=0.0)
    rows: list[tuple[float, ...]] = []
    n_steps = round(sc.duration_s * sc.physics_rate_hz)
    out = None
    for k in range(n_steps + 1):
        if k % ratio == 0:
            est = plant.estimate()
            out = ctrl.step(est, ref, gains)
            if reduced:
                inputs = ReducedInputs(out.u1_n, out.u2_n, out.u3_n, out.u4_nm)
            else:
                inputs = esc_inputs(af, out.rotor_speed_cmd_radps)
        if k % sample_every == 0:
            est = plant.estimate()
            if reduced:
                u = (out.u1_n, out.u2_n, out.u3_n, out.u4_nm)
                omegas = (math.nan,) * 4
            else:
                t_, tx, ty, tz = plant.thrust_and_torques()  # type: ignore[union-attr]
                u = (t_, tx / af.arm_length_m, ty / af.arm_length_m, tz)
                omegas = plant.rotor_speeds_radps  # type: ignore[union-attr]
            rows.append((k * dt, est.roll, est.pitch, est.yaw, est.x, est.y, est.z, est.vx, est.vy, est.vz,
                         *u, *omegas, out.roll_d, out.pitch_d))
        if k < n_steps:
            plant.step(inputs)
    return rows
