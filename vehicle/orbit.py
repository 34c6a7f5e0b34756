"""DO_ORBIT as PX4 flies it (FlightTaskOrbit): the orbit's state and its guidance.

The mode decides once per command: :func:`apply_orbit` turns a
:class:`~vehicle.interface.OrbitCommand` into the next :class:`Orbit` (None
keeps a value; a first orbit starts from FlightTaskOrbit's activation values:
radius 1 m, 1 m/s clockwise, the centre 1 m south of the vehicle), and
:func:`orbit_guidance` into a Guidance whose orbit law
(:func:`vehicle.guidance.orbit_velocity`) the shaper runs every control step,
for one vehicle or a swarm's arrays alike.

As FlightTaskOrbit: the radius is clipped to 1 m .. MC_ORBIT_RAD_MAX; a speed
at or above MPC_XY_VEL_MAX, or one whose centripetal acceleration v^2/r would
reach :data:`ORBIT_ACC_MAX_MPS2`, is refused (the radius wins over speed: a
smaller radius slows the orbit down to fit). The vehicle approaches the circle
radially at up to MPC_XY_CRUISE, where PX4 plans a line to it at that speed.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, replace

from vehicle.guidance import Guidance, YawLaw, ZLaw
from vehicle.interface import OrbitCommand, OrbitStatus
from vehicle.params import ParamValues

ORBIT_RADIUS_MIN_M = 1.0          # FlightTaskOrbit's _radius_min
ORBIT_ACC_MAX_MPS2 = 2.0          # the centripetal acceleration an orbit may ask
_START_SPEED_MPS = 1.0            # FlightTaskOrbit::activate


class OrbitYaw(enum.IntEnum):
    """MAVLink's ORBIT_YAW_BEHAVIOUR."""

    FRONT_TO_CENTRE = 0
    HOLD_INITIAL_HEADING = 1
    UNCONTROLLED = 2
    FRONT_TANGENT = 3
    RC_CONTROLLED = 4
    UNCHANGED = 5


@dataclass(frozen=True, slots=True)
class Orbit:
    """An orbit being flown, local NED. ``speed_mps`` signed: + clockwise from above."""

    radius_m: float
    speed_mps: float
    yaw: OrbitYaw
    centre_n_m: float
    centre_e_m: float
    down_m: float
    initial_heading_rad: float

    @property
    def status(self) -> OrbitStatus:
        """ORBIT_EXECUTION_STATUS material: the radius carries the direction's sign."""
        return OrbitStatus(math.copysign(self.radius_m, self.speed_mps), self.centre_n_m, self.centre_e_m,
                           self.down_m)


def apply_orbit(cmd: OrbitCommand, current: Orbit | None, north_m: float, east_m: float, down_m: float,
                yaw_rad: float, pv: ParamValues) -> Orbit | str:
    """The orbit a command asks for, from the current one (None: not orbiting yet),
    or why it is refused."""
    if current is None:
        current = Orbit(ORBIT_RADIUS_MIN_M, _START_SPEED_MPS, OrbitYaw.FRONT_TO_CENTRE,
                        north_m - ORBIT_RADIUS_MIN_M, east_m, down_m, yaw_rad)
    values = [v for v in (cmd.radius_m, cmd.speed_mps, cmd.centre_n_m, cmd.centre_e_m, cmd.down_m) if v is not None]
    if not all(math.isfinite(v) for v in values):
        return "Orbit rejected: parameters must be finite"
    clockwise = current.speed_mps > 0.0
    radius, speed = current.radius_m, abs(current.speed_mps)
    if cmd.radius_m is not None:
        if cmd.radius_m == 0.0:
            return "Orbit rejected: radius must not be 0"
        clockwise = cmd.radius_m > 0.0
        radius = min(max(abs(cmd.radius_m), ORBIT_RADIUS_MIN_M), pv["MC_ORBIT_RAD_MAX"])
        if speed * speed >= ORBIT_ACC_MAX_MPS2 * radius:        # FlightTaskOrbit::setRadius
            speed = math.sqrt(ORBIT_ACC_MAX_MPS2 * radius) * 0.999
    if cmd.speed_mps is not None:
        speed = abs(cmd.speed_mps)
        if speed >= pv["MPC_XY_VEL_MAX"]:
            return f"Orbit rejected: speed {speed:g} m/s not below MPC_XY_VEL_MAX {pv['MPC_XY_VEL_MAX']:g}"
        if speed * speed >= ORBIT_ACC_MAX_MPS2 * radius:
            return (f"Orbit rejected: {speed:g} m/s on a {radius:g} m radius needs more than "
                    f"{ORBIT_ACC_MAX_MPS2:g} m/s^2")
    yaw = current.yaw
    if cmd.yaw_behaviour is not None and cmd.yaw_behaviour != OrbitYaw.UNCHANGED:
        try:
            yaw = OrbitYaw(cmd.yaw_behaviour)
        except ValueError:
            return f"Orbit rejected: yaw behaviour {cmd.yaw_behaviour} unknown"
    centre_n = current.centre_n_m if cmd.centre_n_m is None or cmd.centre_e_m is None else cmd.centre_n_m
    centre_e = current.centre_e_m if cmd.centre_n_m is None or cmd.centre_e_m is None else cmd.centre_e_m
    down = current.down_m if cmd.down_m is None else cmd.down_m
    if down > 0.0:
        return f"Orbit rejected: altitude {-down:g} m is below home"
    if -down > pv["MQ_ALT_MAX"]:
        return f"Orbit rejected: altitude {-down:g} m above MQ_ALT_MAX {pv['MQ_ALT_MAX']:g}"
    return replace(current, radius_m=radius, speed_mps=speed if clockwise else -speed, yaw=yaw,
                   centre_n_m=centre_n, centre_e_m=centre_e, down_m=down, initial_heading_rad=yaw_rad)


_YAW_LAW = {
    OrbitYaw.FRONT_TO_CENTRE: YawLaw.FACE_CENTRE,
    OrbitYaw.FRONT_TANGENT: YawLaw.TANGENT,
    OrbitYaw.HOLD_INITIAL_HEADING: YawLaw.SLEW,
}


def orbit_guidance(orbit: Orbit, pv: ParamValues) -> Guidance:
    """The reference while orbiting: the orbit law horizontally, the orbit's altitude
    vertically, the yaw as ORBIT_YAW_BEHAVIOUR says (uncontrolled and RC-controlled
    keep the heading: there are no sticks in an orbit here)."""
    return Guidance(True, ZLaw.RAMP, orbit.down_m, pv["MPC_Z_VEL_MAX_UP"], pv["MPC_Z_VEL_MAX_DN"], pv["MQ_Z_P"],
                    speed_max_mps=pv["MPC_XY_VEL_MAX"], yaw_law=_YAW_LAW.get(orbit.yaw, YawLaw.HOLD),
                    yaw_target_rad=orbit.initial_heading_rad, yaw_rate_radps=pv.yaw_rate_auto_radps,
                    orbit_radius_m=orbit.radius_m, orbit_speed_mps=orbit.speed_mps,
                    orbit_centre_n_m=orbit.centre_n_m, orbit_centre_e_m=orbit.centre_e_m,
                    orbit_approach_mps=pv["MPC_XY_CRUISE"])
