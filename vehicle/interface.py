"""The vehicle's small interface: commands in, snapshots and events out.

Everything outside ``vehicle/`` (MAVLink, zenoh, logs, tools) talks to the
aircraft only through these types. They are frozen and carry their frame and
unit in their names; a value the vehicle cannot use is rejected by the vehicle
(one code path for every bridge), answered with a :class:`CommandResult` that
says why.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from vehicle.geofence import Geofence
from vehicle.rally import RallyPoint

if TYPE_CHECKING:
    from vehicle.health_checks import CheckFailure


class FlightMode(enum.Enum):
    """Flight modes with PX4's custom-mode numbers: value = (main_mode, sub_mode).

    PX4 packs them into HEARTBEAT.custom_mode as main << 16 | sub << 24.
    """

    ALTCTL = (2, 0)      # altitude control: sticks tilt the vehicle, throttle sets the climb rate
    POSCTL = (3, 0)      # position control: sticks set velocities; centred, it holds position
    OFFBOARD = (6, 0)    # follows external setpoints
    TAKEOFF = (4, 2)     # AUTO.TAKEOFF
    HOLD = (4, 3)        # AUTO.LOITER ("Hold" in QGroundControl)
    RTL = (4, 5)         # AUTO.RTL
    LAND = (4, 6)        # AUTO.LAND
    MISSION = (4, 4)     # AUTO.MISSION: flies the vehicle's mission (vehicle.mission_exec)
    ORBIT = (3, 1)       # POSCTL sub mode POSCTL_ORBIT: PX4's nav state ORBIT (DO_ORBIT)

    @property
    def px4_custom_mode(self) -> int:
        main, sub = self.value
        return (main << 16) | (sub << 24)

    @classmethod
    def from_px4(cls, main_mode: int, sub_mode: int = 0) -> FlightMode | None:
        """The mode for PX4's (main, sub) numbers, or None if we do not fly it.

        POSCTL sub modes (orbit, slow) are read as POSCTL. AUTO with sub mode 0
        is None (PX4's Commander reads it as AUTO.MISSION; here AUTO.MISSION is sub mode 4).
        """
        if main_mode == 3:
            return cls.POSCTL
        for mode in cls:
            if mode.value == (main_mode, sub_mode):
                return mode
        return None

    @classmethod
    def from_custom_mode(cls, custom_mode: int) -> FlightMode | None:
        return cls.from_px4((custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF)


class LandedState(enum.IntEnum):
    """Same numbers as MAVLink's MAV_LANDED_STATE."""

    UNDEFINED = 0
    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


class Result(enum.IntEnum):
    """Same numbers as MAVLink's MAV_RESULT, so bridges map them one to one."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4
    IN_PROGRESS = 5


@dataclass(frozen=True, slots=True)
class CommandResult:
    result: Result
    reason: str = ""

    @property
    def accepted(self) -> bool:
        return self.result == Result.ACCEPTED


def boot_ms(time_s: float) -> int:
    """Simulated seconds -> MAVLink's time_boot_ms (the 1e-6 keeps k/1000 s on k ms)."""
    return int(time_s * 1000.0 + 1e-6)


class Severity(enum.IntEnum):
    """Same numbers as MAVLink's MAV_SEVERITY."""

    EMERGENCY = 0
    ALERT = 1
    CRITICAL = 2
    ERROR = 3
    WARNING = 4
    NOTICE = 5
    INFO = 6
    DEBUG = 7


@dataclass(frozen=True, slots=True)
class Event:
    """Something the vehicle wants the operator to read (STATUSTEXT, logs)."""

    time_s: float
    severity: Severity
    text: str

    @property
    def time_boot_ms(self) -> int:
        return boot_ms(self.time_s)


class SetpointFrame(enum.Enum):
    LOCAL_NED = "local_ned"   # x north, y east, z down, origin at home
    BODY_NED = "body_ned"     # axes yawed with the vehicle (PX4's BODY_NED); z down


Axis3 = tuple[float | None, float | None, float | None]
NONE3: Axis3 = (None, None, None)


@dataclass(frozen=True, slots=True)
class Setpoint:
    """An external setpoint (OFFBOARD). None means "this axis is not commanded".

    Per axis, a position wins over a velocity (the velocity then feeds forward);
    an axis with neither holds. For BODY_NED, position is an offset from the
    vehicle's position at receipt, and velocity is rotated by the yaw at receipt.
    Yaw and yaw rate: a yaw angle is tracked; a yaw rate alone turns at that
    rate; neither keeps the heading.
    """

    frame: SetpointFrame = SetpointFrame.LOCAL_NED
    position_m: Axis3 = NONE3
    velocity_mps: Axis3 = NONE3
    yaw_rad: float | None = None
    yaw_rate_radps: float | None = None


@dataclass(frozen=True, slots=True)
class AttitudeSetpoint:
    """An external attitude or body-rate setpoint with collective thrust (OFFBOARD),
    as PX4 reads SET_ATTITUDE_TARGET.

    ``q_wxyz``: the attitude, body FRD -> local NED (None: body rates instead).
    ``body_rates_frd_radps``: per axis, used only without an attitude (None: that
    axis holds its angle). ``thrust``: collective thrust along -z_body as a
    fraction 0..1 of the airframe's maximum (None: the altitude law holds the
    altitude). The attitude goes straight to the paper's attitude law (Eq. 33),
    the thrust to u1; body rates are tracked by the same exact linearization at
    the rate level.
    """

    q_wxyz: tuple[float, float, float, float] | None = None
    body_rates_frd_radps: Axis3 = NONE3
    thrust: float | None = None


# ---- commands: what a bridge turns MAVLink or zenoh messages into -------------


@dataclass(frozen=True, slots=True)
class Reposition:
    """Go to a point and hold there (DO_REPOSITION, QGC's "Go to location" and Pause).

    Local NED metres from home; None keeps that axis where the vehicle is now (so a
    reposition that keeps every axis is QGC's Pause).
    ``speed_mps`` None: MPC_XY_CRUISE (or the DO_CHANGE_SPEED one). ``change_mode``:
    switch to HOLD first, as PX4 does with MAV_DO_REPOSITION_FLAGS_CHANGE_MODE; without
    it the reposition applies only in HOLD."""

    north_m: float | None = None
    east_m: float | None = None
    down_m: float | None = None
    speed_mps: float | None = None
    yaw_rad: float | None = None
    change_mode: bool = True


@dataclass(frozen=True, slots=True)
class ChangeSpeed:
    """DO_CHANGE_SPEED: the horizontal speed of HOLD repositions and RTL's return.
    None goes back to MPC_XY_CRUISE."""

    speed_mps: float | None


@dataclass(frozen=True, slots=True)
class ManualControl:
    """Sticks (MANUAL_CONTROL, a joystick or QGC's virtual one), as PX4 reads them.

    ``pitch_stick`` forward +, ``roll_stick`` right +, ``yaw_stick`` clockwise +,
    each -1..1; ``throttle`` 0..1, 0.5 centred (hold altitude)."""

    pitch_stick: float
    roll_stick: float
    throttle: float
    yaw_stick: float


@dataclass(frozen=True, slots=True)
class Arm:
    force: bool = False


@dataclass(frozen=True, slots=True)
class Disarm:
    force: bool = False


@dataclass(frozen=True, slots=True)
class Takeoff:
    """Climb to altitude_m above home (positive up); None: the MIS_TAKEOFF_ALT parameter."""

    altitude_m: float | None = None


@dataclass(frozen=True, slots=True)
class Land:
    pass


@dataclass(frozen=True, slots=True)
class ReturnToLaunch:
    pass


@dataclass(frozen=True, slots=True)
class SetMode:
    mode: FlightMode


@dataclass(frozen=True, slots=True)
class StartMission:
    """MAV_CMD_MISSION_START: arm if needed and fly the mission in AUTO.MISSION, from
    ``first_seq`` (None: the current item) to ``last_seq`` (None: the end)."""

    first_seq: int | None = None
    last_seq: int | None = None


@dataclass(frozen=True, slots=True)
class SetpointCommand:
    setpoint: Setpoint | AttitudeSetpoint


# -- failsafe inputs: the GCS link as the bridge judges it, injected failures --


@dataclass(frozen=True, slots=True)
class GcsLink:
    """The bridge's judgement of the ground-station link (PX4's data link check):
    ``connected`` False once no GCS heartbeat has arrived for COM_DL_LOSS_T, True
    again at the next one. The bridge judges it because it has the clocks a peer
    is judged by (wall time when the vehicle runs faster than real time); the
    vehicle decides the failsafe (NAV_DLL_ACT after COM_FAIL_ACT_T)."""

    connected: bool


class FailureUnit(enum.IntEnum):
    """What can be failed (MAVLink's FAILURE_UNIT numbers)."""

    SENSOR_GPS = 4
    SYSTEM_BATTERY = 100
    SYSTEM_MOTOR = 101


class FailureType(enum.IntEnum):
    """How it fails (MAVLink's FAILURE_TYPE numbers)."""

    OK = 0
    OFF = 1
    STUCK = 2
    GARBAGE = 3
    WRONG = 4
    SLOW = 5
    DELAYED = 6
    INTERMITTENT = 7


@dataclass(frozen=True, slots=True)
class InjectFailure:
    """MAV_CMD_INJECT_FAILURE as PX4 SITL reads it (allowed by SYS_FAILURE_EN).
    ``instance``: 1-based (motor number, battery); 0 is every instance."""

    unit: FailureUnit
    failure: FailureType
    instance: int = 0


@dataclass(frozen=True, slots=True)
class OrbitCommand:
    """DO_ORBIT, as PX4's FlightTaskOrbit reads it; None keeps the current value.

    ``radius_m``: its sign is the direction (positive clockwise seen from above).
    ``speed_mps``: tangential speed (its sign is ignored; the radius gives the
    direction). ``yaw_behaviour``: MAVLink's ORBIT_YAW_BEHAVIOUR. Centre in local
    NED metres from the origin; ``down_m`` the altitude to orbit at (NED z)."""

    radius_m: float | None = None
    speed_mps: float | None = None
    yaw_behaviour: int | None = None
    centre_n_m: float | None = None
    centre_e_m: float | None = None
    down_m: float | None = None


@dataclass(frozen=True, slots=True)
class SetHome:
    """DO_SET_HOME: home at this local NED point (None: where the vehicle is now).
    RTL returns to home; GF_MAX_HOR_DIST/GF_MAX_VER_DIST count from it."""

    position_ned_m: tuple[float, float, float] | None = None


@dataclass(frozen=True, slots=True)
class UseGeofence:
    """The fence to enforce (local NED), from the FENCE plan."""

    fence: Geofence


@dataclass(frozen=True, slots=True)
class UseRallyPoints:
    """The rally points RTL may choose (local NED), from the RALLY plan."""

    points: tuple[RallyPoint, ...] = ()


Command = (Arm | Disarm | Takeoff | Land | ReturnToLaunch | SetMode | SetpointCommand | ManualControl
           | Reposition | ChangeSpeed | StartMission | OrbitCommand | SetHome | UseGeofence | UseRallyPoints
           | GcsLink | InjectFailure)


@dataclass(frozen=True, slots=True)
class OrbitStatus:
    """What ORBIT_EXECUTION_STATUS reports: signed radius, centre and altitude (local NED)."""

    radius_m: float
    centre_n_m: float
    centre_e_m: float
    down_m: float


# ---- what comes out ----------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Battery:
    voltage_v: float
    current_a: float
    consumed_mah: float
    remaining: float          # 0..1


@dataclass(frozen=True, slots=True)
class Counters:
    """Monotonic counts of what the vehicle refused (bridges add their own)."""

    commands_rejected: int = 0
    setpoints_rejected: int = 0
    physics_steps: int = 0
    control_steps: int = 0


class MissionState(enum.IntEnum):
    """Same numbers as MAVLink's MISSION_STATE (MISSION_CURRENT.mission_state)."""

    UNKNOWN = 0
    NO_MISSION = 1
    NOT_STARTED = 2
    ACTIVE = 3
    PAUSED = 4
    COMPLETE = 5


@dataclass(frozen=True, slots=True)
class MissionProgress:
    """The mission as a ground station sees it. ``reached``: the most recent items
    reached (oldest first, at most vehicle.mission_exec.REACHED_KEPT), ``reached_count`` the number ever
    reached, so a reader that saw count c sends the last (count - c) of ``reached``."""

    current_seq: int = 0
    total: int = 0
    state: MissionState = MissionState.NO_MISSION
    in_mission_mode: bool = False
    reached: tuple[int, ...] = ()
    reached_count: int = 0


@dataclass(frozen=True, slots=True)
class Health:
    """What the vehicle knows of its own health: the SYS_STATUS health bits and
    HEARTBEAT's system_status come from this."""

    gps_ok: bool = True              # False: GPS lost (injected); no position modes
    battery_ok: bool = True          # False: the pack reads disconnected (injected)
    motors_ok: bool = True           # False: a motor has failed (injected)
    prearm_ok: bool = True           # every pre-arm check passes (vehicle.prearm)
    failsafe: bool = False           # a failsafe action is in effect
    crashed: bool = False            # a crash was detected (vehicle.crash) since arming


@dataclass(frozen=True, slots=True)
class Snapshot:
    """The vehicle at one instant of simulated time. Telemetry, logs and zenoh
    serialize this and nothing else."""

    time_s: float                                  # simulated time since boot
    position_ned_m: tuple[float, float, float]
    velocity_ned_mps: tuple[float, float, float]
    acceleration_ned_mps2: tuple[float, float, float]
    q_wxyz: tuple[float, float, float, float]      # body FRD -> local NED
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    omega_frd_radps: tuple[float, float, float]    # body rates p, q, r
    rotor_speed_radps: tuple[float, float, float, float]   # motors 1 front, 2 right, 3 rear, 4 left
    motor_voltage_v: tuple[float, float, float, float]
    motor_output: tuple[float, float, float, float]         # 0..1 of the maximum rotor speed
    thrust_n: float                                # u1 commanded by the controller
    torque_nm: tuple[float, float, float]          # l*u2, l*u3, u4 commanded
    armed: bool
    mode: FlightMode
    landed_state: LandedState
    battery: Battery
    setpoint: Setpoint | AttitudeSetpoint | None   # the active OFFBOARD setpoint, if any
    counters: Counters = field(default_factory=Counters)
    health: Health = field(default_factory=Health)
    mission: MissionProgress = field(default_factory=MissionProgress)   # AUTO.MISSION's progress
    home_ned_m: tuple[float, float, float] = (0.0, 0.0, 0.0)   # DO_SET_HOME moves it from the origin
    orbit: OrbitStatus | None = None               # while in ORBIT
    checks: tuple[CheckFailure, ...] = ()          # the failing health and arming checks (vehicle.health_checks)

    @property
    def time_boot_ms(self) -> int:
        return boot_ms(self.time_s)

    @property
    def time_usec(self) -> int:
        return int(self.time_s * 1e6 + 0.5)

    @property
    def altitude_m(self) -> float:
        """Height above home, positive up."""
        return -self.position_ned_m[2]
