"""Flight modes with PX4 semantics: arming, takeoff, hold, offboard, land, RTL.

A state machine over simulated time that decides rarely. ``submit(command,
now, est)`` decides a command at once with PX4's answers: a command refused
because of the vehicle's state (arming in LAND, disarming in the air, OFFBOARD
without a stream) is TEMPORARILY_REJECTED, as PX4's Commander answers; a
command with an unusable value is DENIED.

Between commands the modes do not run every control step. Each decision
(``decide``) leaves a :class:`~vehicle.guidance.Guidance` -- how the
controller's reference moves until the next decision -- and a
:class:`~vehicle.guidance.Watch` -- the timer and the conditions (an altitude
reached, home reached, the ground touched or left) that call for the next
one. The driver (a solo Vehicle through :meth:`FlightModes.update`, or a
swarm over arrays) shapes the reference every control step with
:func:`~vehicle.guidance.shape_reference` and calls ``decide`` only when
:func:`~vehicle.guidance.wake` says so, or after a command or a parameter
change. The modes never touch the plant.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable

from vehicle.control import Estimate, Reference
from vehicle.failsafe import FailsafeModes
from vehicle.geofence import CHECK_PERIOD_S, FenceLimits, FenceMonitor, Geofence, GeofenceAction, areas_containing
from vehicle.guidance import Guidance, Watch, YawLaw, ZLaw, shape_reference, wake
from vehicle.landing import TAKEOFF_DETECT_ALT_M, GroundEvent, LandingDetector
from vehicle.health_checks import can_arm
from vehicle.prearm import POSITION_MODES, prearm_checks
from vehicle.interface import (
    Arm,
    Command,
    CommandResult,
    Disarm,
    Event,
    FlightMode,
    GcsLink,
    InjectFailure,
    Land,
    LandedState,
    Result,
    ReturnToLaunch,
    SetMode,
    AttitudeSetpoint,
    ChangeSpeed,
    ManualControl,
    Reposition,
    Setpoint,
    SetpointCommand,
    Severity,
    StartMission,
    Takeoff,
    OrbitCommand,
    OrbitStatus,
    SetHome,
    UseGeofence,
    UseRallyPoints,
)
from vehicle.mission_exec import MissionAction, MissionExecutor
from vehicle.orbit import Orbit, apply_orbit, orbit_guidance
from vehicle.params import ParameterStore, ParamValues
from vehicle.plan import PlanStore
from vehicle.rally import RallyPoint, RtlDestination, RtlDestinationKind, rtl_destination
from vehicle.setpoints import (
    NedAttitude,
    NedSetpoint,
    attitude_to_ned,
    check_attitude,
    check_limits,
    check_values,
    to_ned,
)

# OFFBOARD needs setpoints faster than 2 Hz: the newest must be this fresh.
_OFFBOARD_STREAM_MAX_AGE_S = 0.5
# Takeoff is done this close to its altitude with the reference settled; RTL's
# climb this close to its altitude; RTL is home this close to it and this slow.
_TAKEOFF_DONE_ALT_TOL_M = 0.1
_TAKEOFF_DONE_REF_TOL_M = 0.05
_RTL_CLIMB_TOL_M = 0.2
_RTL_HOME_RADIUS_M = 0.3
_RTL_HOME_SPEED_MPS = 0.3


STICK_MODES = (FlightMode.POSCTL, FlightMode.ALTCTL)


class BatteryLevel(enum.IntEnum):
    """PX4's battery warning levels (battery_status.warning)."""

    OK = 0
    LOW = 1
    CRITICAL = 2
    EMERGENCY = 3


class RtlPhase(enum.Enum):
    CLIMB = "climb"
    RETURN = "return"
    LAND = "land"


class FlightModes(FailsafeModes):
    def __init__(self, params: ParameterStore, on_dirty: Callable[[], None] | None = None,
                 plans: PlanStore | None = None) -> None:
        """``on_dirty`` is called whenever a decision becomes due outside the watch
        (a command, a setpoint, a parameter change, a plan change): a swarm marks
        the vehicle. ``plans``: the vehicle's own, flown in AUTO.MISSION."""
        self.params = params
        self.armed = False
        self.mode = FlightMode.HOLD
        self.landing = LandingDetector()
        self.landed_state = LandedState.ON_GROUND
        self.events: list[Event] = []
        self.commands_rejected = 0
        self.setpoints_rejected = 0
        self.guidance = Guidance()
        self.watch = Watch()
        self.dirty = True                 # a decision is due at the next control step
        self._on_dirty = on_dirty
        # the reference shaper's state: the driver's between decisions
        self.z_ref = 0.0
        self.yaw_ref = 0.0
        self._z_ref_set: float | None = None      # set by a command, applied at the next decision
        self._yaw_ref_set: float | None = None
        self._setpoint: NedSetpoint | NedAttitude | None = None
        self.battery_level = BatteryLevel.OK
        self._cruise_mps: float | None = None             # DO_CHANGE_SPEED's, else MPC_XY_CRUISE
        self._reposition_mps: float | None = None         # the current reposition's, in HOLD
        self._sticks = ManualControl(0.0, 0.0, 0.5, 0.0)
        self._sticks_time_s = -math.inf
        self._sticks_centred = (True, True, True)        # horizontal, vertical, yaw: holding
        self._setpoint_time_s = -math.inf
        self._hold_n = 0.0
        self._hold_e = 0.0
        self._hold_z = 0.0
        self._takeoff_alt_m = 0.0
        self._rtl_phase = RtlPhase.CLIMB
        self._rtl_z = 0.0
        self._rtl_dest = RtlDestination(RtlDestinationKind.HOME, 0.0, 0.0)
        self.home_ned_m = (0.0, 0.0, 0.0)             # DO_SET_HOME moves home from the origin
        self.fence = FenceMonitor()
        self._fence_pv: ParamValues | None = None
        self.rally_points: tuple[RallyPoint, ...] = ()
        self.orbit: Orbit | None = None
        self._initialized = False
        self._init_failsafes()                  # vehicle.failsafe.FailsafeModes
        params.subscribe(lambda name: self._mark_dirty())
        self.mission = MissionExecutor(PlanStore() if plans is None else plans, self.notify)
        self.mission.plans.subscribe(lambda: None if self.mission.moving_current else self._mark_dirty())

    @property
    def landed(self) -> bool:
        """On the ground, as the landing detector last decided."""
        return self.landing.landed

    def _mark_dirty(self) -> None:
        self.dirty = True
        if self._on_dirty is not None:
            self._on_dirty()

    # ---------------------------------------------------------------- commands

    def submit(self, command: Command, now: float, est: Estimate) -> CommandResult:
        self._mark_dirty()
        if isinstance(command, SetpointCommand):
            return self._accept_setpoint(command.setpoint, now, est)
        if isinstance(command, ManualControl):
            return self._accept_sticks(command, now)
        if isinstance(command, (GcsLink, InjectFailure)):
            return self._failsafe_input(command, now, est)
        refusal = self._position_refusal(command)
        if refusal is not None:
            self.commands_rejected += 1
            return refusal
        if isinstance(command, Reposition):
            result = self._reposition(command, now, est)
            if not result.accepted:
                self.commands_rejected += 1
            return result
        if isinstance(command, SetMode) and command.mode is FlightMode.ORBIT:
            command = OrbitCommand()                      # PX4: FlightTaskOrbit's defaults, or the orbit kept
        if isinstance(command, (OrbitCommand, SetHome, UseGeofence, UseRallyPoints)):
            result = self._place_command(command, now, est)
            if not result.accepted:
                self.commands_rejected += 1
            return result
        result = self._decide(command, now, est)
        if not result.accepted:
            self.commands_rejected += 1
        else:
            self._operator_mode_change(command)
        return result

    def _decide(self, command: Command, now: float, est: Estimate) -> CommandResult:
        pv = self.params.values()
        if isinstance(command, Arm):
            if self.armed:
                return CommandResult(Result.ACCEPTED, "already armed")
            if not command.force and self.mode in (FlightMode.LAND, FlightMode.RTL):
                return CommandResult(Result.TEMPORARILY_REJECTED, f"Arming denied: not possible in {self.mode.name}")
            if not command.force and self.mode is FlightMode.OFFBOARD and not self._stream_ok(now, pv):
                return CommandResult(Result.TEMPORARILY_REJECTED, "Arming denied: no offboard setpoint stream")
            if not command.force and not self.landed:
                return CommandResult(Result.TEMPORARILY_REJECTED, "Arming denied: not landed")
            if not command.force and (refused := self._prearm_refusal(now)) is not None:
                return refused
            self._arm(now, est)
            return CommandResult(Result.ACCEPTED)
        if isinstance(command, Disarm):
            if not self.armed:
                return CommandResult(Result.ACCEPTED, "already disarmed")
            if not self.landed and not command.force:
                return CommandResult(Result.TEMPORARILY_REJECTED, "Disarming denied: not landed")
            self._disarm(now, "Disarmed by command" + (" (forced in flight)" if not self.landed else ""))
            return CommandResult(Result.ACCEPTED)
        if isinstance(command, Takeoff):
            alt_min = pv["MIS_TAKEOFF_ALT"]
            alt = alt_min if command.altitude_m is None else command.altitude_m
            if not math.isfinite(alt) or alt > pv["MQ_ALT_MAX"]:
                return CommandResult(Result.DENIED, f"Takeoff denied: altitude {alt:g} m above MQ_ALT_MAX {pv['MQ_ALT_MAX']:g}"
                                     if math.isfinite(alt) else "Takeoff denied: altitude is not finite")
            if alt < alt_min:
                # PX4 (navigator/takeoff.cpp): a target below home + MIS_TAKEOFF_ALT is raised to it
                if alt < alt_min - 0.1:
                    self.notify(now, Severity.WARNING, f"Using minimum takeoff altitude: {alt_min:.2f} m")
                alt = alt_min
            self._takeoff_alt_m = alt
            self._enter(FlightMode.TAKEOFF, now, est)
            return CommandResult(Result.ACCEPTED)
        if isinstance(command, Land):
            self._enter(FlightMode.LAND, now, est)
            return CommandResult(Result.ACCEPTED)
        if isinstance(command, ReturnToLaunch):
            self._enter(FlightMode.RTL, now, est)
            return CommandResult(Result.ACCEPTED)
        if isinstance(command, StartMission):
            return self._start_mission(command, now, est, pv)
        if isinstance(command, SetMode):
            mode = command.mode
            if mode is FlightMode.MISSION and mode is not self.mode:
                reason = self.mission.start(now, est, pv, self.landed)
                if reason:
                    return CommandResult(Result.DENIED, reason)
            if mode is FlightMode.OFFBOARD and not self._stream_ok(now, pv):
                return CommandResult(Result.TEMPORARILY_REJECTED,
                                     "Offboard denied: stream setpoints (> 2 Hz) before switching")
            if mode in STICK_MODES and not self._sticks_ok(now, pv):
                return CommandResult(Result.TEMPORARILY_REJECTED,
                                     f"{mode.name} denied: no manual control input (joystick, MANUAL_CONTROL)")
            if mode is FlightMode.TAKEOFF:
                self._takeoff_alt_m = pv["MIS_TAKEOFF_ALT"]
            if mode is not self.mode:
                self._enter(mode, now, est)
            return CommandResult(Result.ACCEPTED)
        if isinstance(command, ChangeSpeed):
            speed = command.speed_mps
            if speed is not None and not (math.isfinite(speed) and 0.0 < speed <= pv["MPC_XY_VEL_MAX"]):
                return CommandResult(Result.DENIED, f"Speed change denied: {speed!r} m/s is not in (0, MPC_XY_VEL_MAX]")
            self._cruise_mps = speed
            return CommandResult(Result.ACCEPTED)
        return CommandResult(Result.UNSUPPORTED, f"unsupported command {type(command).__name__}")

    def _start_mission(self, command: StartMission, now: float, est: Estimate, pv: ParamValues) -> CommandResult:
        """PX4's commander: MISSION_START switches to AUTO.MISSION and arms."""
        if not self.armed and not self.landed:
            return CommandResult(Result.TEMPORARILY_REJECTED, "Mission start denied: not landed")
        reason = self.mission.start(now, est, pv, self.landed, command.first_seq, command.last_seq)
        if reason:
            return CommandResult(Result.DENIED, reason)
        if not self.armed:
            if (refused := self._prearm_refusal(now)) is not None:
                return refused
            self._arm(now, est)
        self._enter(FlightMode.MISSION, now, est)
        return CommandResult(Result.ACCEPTED)

    def _fly_mission(self, now: float, est: Estimate, pv: ParamValues) -> None:
        """The mission executor's decision (AUTO.MISSION, armed), or its look at a changed plan."""
        if self.mode is FlightMode.MISSION and self.armed:
            action = self.mission.step(now, est, self.z_ref, pv, self.landed)
        else:
            action = self.mission.plan_changed(now, self.landed, pv, est)
        if action is MissionAction.RTL:
            self._enter(FlightMode.RTL, now, est)
        elif action is MissionAction.HOLD:
            self._enter(FlightMode.HOLD, now, est)

    def _reposition(self, rp: Reposition, now: float, est: Estimate) -> CommandResult:
        """PX4's reposition: a new hold point, reached at the given speed."""
        pv = self.params.values()
        values = [("north", rp.north_m), ("east", rp.east_m), ("down", rp.down_m), ("speed", rp.speed_mps),
                  ("yaw", rp.yaw_rad)]
        for name, v in values:
            if v is not None and not (isinstance(v, (int, float)) and math.isfinite(v)):
                return CommandResult(Result.DENIED, f"Reposition denied: {name} is not a finite number ({v!r})")
        if not self.armed or self.landed:
            return CommandResult(Result.TEMPORARILY_REJECTED, "Reposition denied: not in the air")
        if rp.speed_mps is not None and not 0.0 < rp.speed_mps <= pv["MPC_XY_VEL_MAX"]:
            return CommandResult(Result.DENIED, f"Reposition denied: speed {rp.speed_mps:g} m/s > MPC_XY_VEL_MAX")
        # PX4's navigator: an axis not given is where the vehicle is now (so all kept is a pause)
        n = est.x if rp.north_m is None else rp.north_m
        e = est.y if rp.east_m is None else rp.east_m
        if math.hypot(n, e) > pv["MQ_POS_MAX"]:
            return CommandResult(Result.DENIED, f"Reposition denied: {math.hypot(n, e):.0f} m from home > MQ_POS_MAX")
        if rp.down_m is not None and not -pv["MQ_ALT_MAX"] <= rp.down_m <= -TAKEOFF_DETECT_ALT_M:
            return CommandResult(Result.DENIED, f"Reposition denied: altitude {-rp.down_m:.1f} m is out of range")
        if self.mode is not FlightMode.HOLD:
            if not rp.change_mode:
                return CommandResult(Result.TEMPORARILY_REJECTED, "Reposition ignored: not in HOLD")
            self._enter(FlightMode.HOLD, now, est)
        self._hold_n, self._hold_e = n, e
        self._hold_z = est.z if rp.down_m is None else rp.down_m
        if rp.yaw_rad is not None:
            self._set_yaw_ref(rp.yaw_rad)
        self._reposition_mps = rp.speed_mps
        return CommandResult(Result.ACCEPTED)

    def _accept_setpoint(self, sp: Setpoint | AttitudeSetpoint, now: float, est: Estimate) -> CommandResult:
        if isinstance(sp, AttitudeSetpoint):
            reason = check_attitude(sp, self.params.values())
            ned = None if reason else attitude_to_ned(sp)
        else:
            reason = check_values(sp)
            ned = None if reason else to_ned(sp, est)
            reason = reason or check_limits(sp, ned, self.params.values())
        if reason:
            self.setpoints_rejected += 1
            return CommandResult(Result.DENIED, reason)
        self._refresh_offboard_holds(est)
        self._setpoint = ned
        self._setpoint_time_s = now
        return CommandResult(Result.ACCEPTED)

    def _accept_sticks(self, sticks: ManualControl, now: float) -> CommandResult:
        pv = self.params.values()
        if pv["COM_RC_IN_MODE"] == 0:
            return CommandResult(Result.DENIED, "manual control ignored: COM_RC_IN_MODE is 0 (RC only)")
        named = (("pitch", sticks.pitch_stick, -1.0), ("roll", sticks.roll_stick, -1.0),
                 ("throttle", sticks.throttle, 0.0), ("yaw", sticks.yaw_stick, -1.0))
        for name, value, low in named:
            if not isinstance(value, (int, float)) or not math.isfinite(value) or not low <= value <= 1.0:
                return CommandResult(Result.DENIED, f"manual control rejected: {name} {value!r} outside {low:g}..1")
        self._sticks = sticks
        self._sticks_time_s = now
        return CommandResult(Result.ACCEPTED)

    def _sticks_ok(self, now: float, pv: ParamValues) -> bool:
        return now - self._sticks_time_s <= pv["COM_RC_LOSS_T"]

    def _stream_ok(self, now: float, pv: ParamValues) -> bool:
        return now - self._setpoint_time_s <= min(_OFFBOARD_STREAM_MAX_AGE_S, pv["COM_OF_LOSS_T"])

    # ---------------------------------------------------------------- transitions

    def notify(self, now: float, severity: Severity, text: str) -> None:
        """Queue an operator message (STATUSTEXT material)."""
        self.events.append(Event(now, severity, text))

    @property
    def active_setpoint(self) -> Setpoint | AttitudeSetpoint | None:
        """The last accepted external setpoint, as it was sent."""
        return None if self._setpoint is None else self._setpoint.original

    def _set_z_ref(self, z: float) -> None:
        self.z_ref = self._z_ref_set = z

    def _set_yaw_ref(self, yaw: float) -> None:
        self.yaw_ref = self._yaw_ref_set = yaw

    def _arm(self, now: float, est: Estimate) -> None:
        self.armed = True
        self.landing.on_arm(now)
        self.crash.on_arm()
        self._capture_hold(est)
        self._set_z_ref(est.z)
        self.notify(now, Severity.INFO, "Armed")

    def _disarm(self, now: float, why: str) -> None:
        self.armed = False
        self._failsafe_pending, self._failsafe_flag = None, False
        self.notify(now, Severity.INFO, why)

    def _capture_hold(self, est: Estimate) -> None:
        self._hold_n, self._hold_e, self._hold_z = est.x, est.y, est.z
        self._set_yaw_ref(est.yaw)

    def _enter(self, mode: FlightMode, now: float, est: Estimate) -> None:
        # no position estimate (GPS lost): every position mode is PX4's Descend instead
        self._descend = not self.failures.gps_ok and mode in POSITION_MODES
        if self._descend:
            mode = FlightMode.LAND
        previous = self.mode
        self.mode = mode
        self._reposition_mps = None
        if mode in STICK_MODES:
            self._sticks_centred = (True, True, True)    # a deflected stick moves from here
        if mode in (FlightMode.HOLD, FlightMode.POSCTL, FlightMode.ALTCTL, FlightMode.TAKEOFF, FlightMode.LAND):
            self._capture_hold(est)
            if self.landed:
                self._set_z_ref(est.z)
        if mode is FlightMode.MISSION:
            self._capture_hold(est)
            if self.landed:
                self._set_z_ref(est.z)
        elif previous is FlightMode.MISSION:
            self.mission.pause()            # HOLD (or any mode) pauses; the current item stays
        if mode is FlightMode.RTL:
            # PX4: return at RTL_RETURN_ALT, or higher if already higher
            self._rtl_phase = RtlPhase.CLIMB
            self._rtl_z = min(self.home_ned_m[2] - self.params.values()["RTL_RETURN_ALT"], est.z)
            self._choose_rtl_destination(est)
            self._set_yaw_ref(est.yaw)
            if self.landed:
                self._set_z_ref(est.z)
        if previous is not mode:
            self.notify(now, Severity.INFO, f"Mode {mode.name}")

    def _refresh_offboard_holds(self, est: Estimate) -> None:
        """What an axis holds when a later setpoint leaves it out: where the vehicle is
        on a velocity-commanded axis, the reference on a velocity-commanded altitude."""
        sp, g = self._setpoint, self.guidance
        if not isinstance(sp, NedSetpoint) or self.mode is not FlightMode.OFFBOARD or not g.flying:
            return
        pn, pe, _ = sp.position_m
        vn, ve, _ = sp.velocity_mps
        if pn is None and vn is not None:
            self._hold_n = est.x
        if pe is None and ve is not None:
            self._hold_e = est.y
        if g.z_law == ZLaw.VELOCITY:
            self._hold_z = self.z_ref

    # ---------------------------------------------------------------- decisions

    def update(self, now: float, est: Estimate, dt: float, battery_remaining: float = 1.0) -> Reference | None:
        """One control step of a solo vehicle: decide if due, then shape the reference.
        Returns the controller's reference, or None when the rotors should idle
        (armed on the ground) or stop (disarmed)."""
        if self.dirty or wake(self.watch, self.guidance, now, est.x, est.y, est.z, est.vx, est.vy, est.vz,
                              self.z_ref, battery_remaining, est.roll, est.pitch):
            self.decide(now, est, self.z_ref, self.yaw_ref, battery_remaining)
        ref, self.z_ref, self.yaw_ref = shape_reference(self.guidance, self.z_ref, self.yaw_ref, est.z, est.yaw, dt,
                                                        x_n_m=est.x, y_e_m=est.y)
        return ref if self.armed and self.guidance.flying else None

    def decide(self, now: float, est: Estimate, z_ref: float, yaw_ref: float, battery_remaining: float = 1.0) -> None:
        """Decide now: transitions, then the guidance and the watch until the next
        decision. ``z_ref`` and ``yaw_ref`` are the shaper's values now; the
        (possibly changed) values are left in ``self.z_ref`` and ``self.yaw_ref``."""
        self.dirty = False
        self.z_ref = z_ref if self._z_ref_set is None else self._z_ref_set
        self.yaw_ref = yaw_ref if self._yaw_ref_set is None else self._yaw_ref_set
        pv = self.params.values()
        if not self._initialized:
            self._capture_hold(est)
            self._set_z_ref(est.z)
            self._initialized = True
        self._refresh_offboard_holds(est)
        was_on_ground = self.landing.ground_seen
        self._detect_landing(now, est, pv)
        self._detect_crash(now, est, pv, touched_down=self.landing.ground_seen and not was_on_ground)
        self._run_pending_failsafe(now, est)
        if self.mode in STICK_MODES and not self._sticks_ok(now, pv):
            self._stick_loss(now, est, pv)
        self._battery_failsafe(now, est, pv, battery_remaining)
        self._geofence_check(now, est, pv)
        if self.mode is FlightMode.OFFBOARD and now - self._setpoint_time_s > pv["COM_OF_LOSS_T"]:
            self._enter(FlightMode.HOLD, now, est)
            self.notify(now, Severity.WARNING, "Failsafe: offboard lost, switching to HOLD")
        self._fly_mission(now, est, pv)
        if self.armed:
            self._transitions(now, est)
            self.guidance = self._guidance(est, pv)
            self.landed_state = self._landed_state()
        else:
            self.guidance = Guidance(flying=False)
            self.landed_state = LandedState.ON_GROUND if self.landed else LandedState.IN_AIR
        self.checks = prearm_checks(self, pv)      # also while armed: PX4 reports what may still run
        self.prearm_ok = self.armed or can_arm(self.checks, self.mode)
        self.watch = self._watch(pv, est)
        self._z_ref_set = self._yaw_ref_set = None

    def _detect_landing(self, now: float, est: Estimate, pv: ParamValues) -> None:
        event = self.landing.detect(now, est.z, est.vz, self.armed, pv)
        if event is GroundEvent.TAKEOFF and self.armed:
            self.notify(now, Severity.INFO, "Takeoff detected")
        elif event is GroundEvent.AUTO_DISARM:
            self._disarm(now, "Disarmed by auto disarm on the ground")
        elif event is GroundEvent.LANDED:
            self.notify(now, Severity.INFO, "Landing detected")
            self._capture_hold(est)

    def _transitions(self, now: float, est: Estimate) -> None:
        """The mode's own ends: takeoff reached, RTL's climb done, home reached."""
        if self.mode is FlightMode.TAKEOFF:
            target = -self._takeoff_alt_m
            if -est.z >= self._takeoff_alt_m - _TAKEOFF_DONE_ALT_TOL_M and \
                    abs(self.z_ref - target) < _TAKEOFF_DONE_REF_TOL_M:
                self._enter(FlightMode.HOLD, now, est)
                self._hold_z = target
        elif self.mode is FlightMode.RTL and not self.landed:
            if self._rtl_phase is RtlPhase.CLIMB and est.z <= self._rtl_z + _RTL_CLIMB_TOL_M:
                self._rtl_phase = RtlPhase.RETURN
                self.notify(now, Severity.INFO, "RTL: returning home" if self._rtl_dest.kind is RtlDestinationKind.HOME
                            else "RTL: returning to rally point")
            dest = self._rtl_dest
            if self._rtl_phase is RtlPhase.RETURN and math.hypot(est.x - dest.north_m, est.y - dest.east_m) \
                    < _RTL_HOME_RADIUS_M and math.hypot(est.vx, est.vy) < _RTL_HOME_SPEED_MPS:
                self._rtl_phase = RtlPhase.LAND
                self._hold_n, self._hold_e = dest.north_m, dest.east_m
                self.notify(now, Severity.INFO, f"RTL: landing at {dest.kind.value}")

    def _landed_state(self) -> LandedState:
        if self.landed:
            return LandedState.ON_GROUND
        if self.mode is FlightMode.TAKEOFF:
            return LandedState.TAKEOFF
        if self.mode is FlightMode.LAND or (self.mode is FlightMode.RTL and self._rtl_phase is RtlPhase.LAND):
            return LandedState.LANDING
        if self.mode is FlightMode.MISSION and self.mission.taking_off():
            return LandedState.TAKEOFF
        if self.mode is FlightMode.MISSION and self.mission.landing():
            return LandedState.LANDING
        return LandedState.IN_AIR

    def _watch(self, pv: ParamValues, est: Estimate) -> Watch:
        """What calls for the next decision, given the state just decided."""
        timers = [math.inf, self.fence.next_check_s]
        if self.mode is FlightMode.OFFBOARD:
            timers.append(self._setpoint_time_s + pv["COM_OF_LOSS_T"])
        if self.mode in STICK_MODES:
            timers.append(self._sticks_time_s + pv["COM_RC_LOSS_T"])
        timers += self.landing.timers(self.armed, pv)
        timers += self.crash.timers(pv)
        if self._failsafe_pending is not None:
            timers.append(self._failsafe_pending.due_s)
        at_s = min(timers)
        battery = dict(battery_below=self._next_battery_threshold(pv))
        ground = dict(ground_change=not self.landed, ground_seen=self.landing.ground_seen, **battery,
                      **self.crash.watch(self.armed, self.landed, pv))
        if self.landed:                                  # takeoff detection
            return Watch(at_s=at_s, z_at_most_m=math.nextafter(-TAKEOFF_DETECT_ALT_M, -math.inf), **ground)
        if self.armed and self.mode is FlightMode.TAKEOFF:
            return Watch(at_s=at_s, z_at_most_m=-(self._takeoff_alt_m - _TAKEOFF_DONE_ALT_TOL_M),
                         z_ref_within_m=_TAKEOFF_DONE_REF_TOL_M, **ground)
        if self.armed and self.mode is FlightMode.RTL and self._rtl_phase is RtlPhase.CLIMB:
            return Watch(at_s=at_s, z_at_most_m=self._rtl_z + _RTL_CLIMB_TOL_M, **ground)
        if self.armed and self.mode is FlightMode.RTL and self._rtl_phase is RtlPhase.RETURN:
            return Watch(at_s=at_s, near_radius_m=_RTL_HOME_RADIUS_M, near_speed_mps=_RTL_HOME_SPEED_MPS, **ground)
        if self.armed and self.mode is FlightMode.MISSION:
            ends = self.mission.watch_fields(pv, est)
            return Watch(at_s=min(at_s, ends.pop("at_s", math.inf)), **ends, **ground)
        return Watch(at_s=at_s, **ground)

    # -- guidance: what the reference does until the next decision --

    def _guidance(self, est: Estimate, pv: ParamValues) -> Guidance:
        mode = self.mode
        up, dn, kz = pv["MPC_Z_VEL_MAX_UP"], pv["MPC_Z_VEL_MAX_DN"], pv["MQ_Z_P"]
        cruise = self._cruise_mps or pv["MPC_XY_CRUISE"]
        hold = dict(pos_n_m=self._hold_n, pos_e_m=self._hold_e, speed_max_mps=self._reposition_mps or cruise,
                    yaw_law=YawLaw.HOLD)
        if mode is FlightMode.TAKEOFF:
            return Guidance(True, ZLaw.RAMP, -self._takeoff_alt_m, pv["MPC_TKO_SPEED"], dn, kz, **hold)
        if mode is FlightMode.MISSION:
            return self.mission.guidance(est, pv, self.landed, cruise)
        if self.landed and mode is not FlightMode.OFFBOARD and not (mode in STICK_MODES and self._throttle_up()):
            return Guidance(flying=False)                # idle on the ground (sticks: until throttle up)
        if mode is FlightMode.HOLD:
            return Guidance(True, ZLaw.RAMP, self._hold_z, up, dn, kz, **hold)
        if mode is FlightMode.ORBIT and self.orbit is not None:
            return orbit_guidance(self.orbit, pv)
        if mode in STICK_MODES:
            return self._stick_guidance(est, pv)
        land = Guidance(True, ZLaw.DESCEND, vz_mps=pv["MPC_LAND_SPEED"], **hold)
        if mode is FlightMode.LAND:
            return self._descend_guidance(pv) if self._descend else land
        if mode is FlightMode.RTL:
            if self._rtl_phase is RtlPhase.CLIMB:
                return Guidance(True, ZLaw.RAMP, self._rtl_z, up, dn, kz, **hold)
            if self._rtl_phase is RtlPhase.RETURN:
                return Guidance(True, ZLaw.RAMP, self._rtl_z, up, dn, kz, pos_n_m=self._rtl_dest.north_m,
                                pos_e_m=self._rtl_dest.east_m, speed_max_mps=cruise)
            return land
        return self._offboard(est, pv)

    def _offboard(self, est: Estimate, pv: ParamValues) -> Guidance:
        sp = self._setpoint
        assert sp is not None                        # OFFBOARD is entered only with a stream
        if isinstance(sp, NedAttitude):
            return self._offboard_attitude(sp, est, pv)
        pn, pe, pz = sp.position_m
        vn, ve, vz = sp.velocity_mps
        # on the ground, OFFBOARD idles until the setpoint asks to climb
        if self.landed and not ((pz is not None and pz < -TAKEOFF_DETECT_ALT_M) or (vz is not None and vz < -0.1)):
            self._set_z_ref(est.z)
            self._capture_hold(est)
            return Guidance(flying=False)
        up, dn, kz = pv["MPC_Z_VEL_MAX_UP"], pv["MPC_Z_VEL_MAX_DN"], pv["MQ_Z_P"]
        # vertical
        if pz is not None:
            vertical = dict(z_law=ZLaw.RAMP, z_target_m=pz, vz_ff_mps=vz or 0.0)
            self._hold_z = pz
        elif vz is not None:
            vertical = dict(z_law=ZLaw.VELOCITY, vz_mps=vz)
        else:
            vertical = dict(z_law=ZLaw.RAMP, z_target_m=self._hold_z)
        # horizontal, per axis: position, else velocity, else hold
        if pn is None and vn is None:
            pn = self._hold_n
        elif pn is not None:
            self._hold_n = pn
        if pe is None and ve is None:
            pe = self._hold_e
        elif pe is not None:
            self._hold_e = pe
        # yaw
        if sp.yaw_rad is not None:
            yaw = dict(yaw_law=YawLaw.SLEW, yaw_target_rad=sp.yaw_rad, yaw_rate_radps=pv.yaw_rate_auto_radps)
        elif sp.yaw_rate_radps is not None:
            yaw = dict(yaw_law=YawLaw.RATE, yaw_rate_radps=sp.yaw_rate_radps)
        else:
            yaw = dict(yaw_law=YawLaw.HOLD)
        return Guidance(True, z_up_mps=up, z_down_mps=dn, z_gain=kz,
                        pos_n_m=math.nan if pn is None else pn, pos_e_m=math.nan if pe is None else pe,
                        vel_n_mps=vn or 0.0, vel_e_mps=ve or 0.0, speed_max_mps=pv["MPC_XY_VEL_MAX"],
                        **vertical, **yaw)

    def _offboard_attitude(self, sp: NedAttitude, est: Estimate, pv: ParamValues) -> Guidance:
        """PX4's offboard attitude / body-rate control: the attitude straight to the
        attitude law, the thrust straight to u1; without a thrust the altitude law
        holds where the vehicle was. Position is not held (a tilt moves it)."""
        thrust = math.nan if sp.thrust_fraction is None else sp.thrust_fraction
        if self.landed and not thrust > 0.0:
            self._set_z_ref(est.z)
            self._capture_hold(est)
            return Guidance(flying=False)
        if sp.roll_rad is not None:
            self._set_yaw_ref(sp.yaw_rad)                    # the yaw law tracks the setpoint's yaw
            rates = dict(roll_rad=sp.roll_rad, pitch_rad=sp.pitch_rad)
        else:
            p, q, r = (0.0 if v is None else v for v in sp.body_rates_radps)   # an axis left out: no rotation
            rates = dict(p_radps=p, q_radps=q, r_radps=r)
        return Guidance(True, ZLaw.RAMP, self._hold_z, pv["MPC_Z_VEL_MAX_UP"], pv["MPC_Z_VEL_MAX_DN"], pv["MQ_Z_P"],
                        thrust_fraction=thrust, yaw_law=YawLaw.HOLD, **rates)

    # -- the sticks: POSCTL and ALTCTL, PX4's stick semantics --

    def _throttle_up(self) -> bool:
        return self._sticks.throttle > 0.5 + self.params.values()["MPC_HOLD_DZ"]

    def _stick_loss(self, now: float, est: Estimate, pv: ParamValues) -> None:
        """PX4's manual control loss failsafe: NAV_RCL_ACT once COM_RC_LOSS_T has passed."""
        action = int(pv["NAV_RCL_ACT"])
        self.notify(now, Severity.CRITICAL, "Manual control lost")
        if action == 0 or not self.armed:
            return
        target = {1: FlightMode.HOLD, 2: FlightMode.RTL, 3: FlightMode.LAND}[action]
        self.notify(now, Severity.WARNING, f"Failsafe activated: switching to {target.name}")
        self._enter(target, now, est)

    def _stick_guidance(self, est: Estimate, pv: ParamValues) -> Guidance:
        """POSCTL: sticks are body-frame velocities (MPC_VEL_MANUAL at full stick); ALTCTL:
        they are roll and pitch (MPC_MAN_TILT_MAX). Throttle above or below the centre
        climbs or descends at up to MPC_Z_VEL_MAX_UP/DN; yaw stick turns at up to
        MPC_MAN_Y_MAX. A stick back in its deadzone holds where the vehicle is then."""
        s, dz = self._sticks, pv["MPC_HOLD_DZ"]
        up, dn, kz = pv["MPC_Z_VEL_MAX_UP"], pv["MPC_Z_VEL_MAX_DN"], pv["MQ_Z_P"]

        def shaped(v: float) -> float:                   # outside the deadzone, rescaled to 0..1
            return 0.0 if abs(v) <= dz else math.copysign((abs(v) - dz) / (1.0 - dz), v) if dz < 1.0 else 0.0

        fwd, right, climb, turn = shaped(s.pitch_stick), shaped(s.roll_stick), shaped(2.0 * s.throttle - 1.0), \
            shaped(s.yaw_stick)
        was_h, was_v, was_yaw = self._sticks_centred
        centred_h, centred_v, centred_yaw = fwd == 0.0 and right == 0.0, climb == 0.0, turn == 0.0
        if centred_h and not was_h:
            self._hold_n, self._hold_e = est.x, est.y
        if centred_v and not was_v:
            self._hold_z = self.z_ref
        if centred_yaw and not was_yaw:
            self._set_yaw_ref(est.yaw)
        self._sticks_centred = (centred_h, centred_v, centred_yaw)
        if centred_v:
            vertical = dict(z_law=ZLaw.RAMP, z_target_m=self._hold_z)
        else:
            vertical = dict(z_law=ZLaw.VELOCITY, vz_mps=-climb * (up if climb > 0.0 else dn))
        yaw = dict(yaw_law=YawLaw.HOLD) if centred_yaw else \
            dict(yaw_law=YawLaw.RATE, yaw_rate_radps=turn * math.radians(pv["MPC_MAN_Y_MAX"]))
        if self.mode is FlightMode.ALTCTL:
            tilt = math.radians(pv["MPC_MAN_TILT_MAX"])
            horizontal = dict(roll_rad=right * tilt, pitch_rad=-fwd * tilt)     # stick forward: nose down
        elif centred_h:
            horizontal = dict(pos_n_m=self._hold_n, pos_e_m=self._hold_e)
        else:
            c, sn = math.cos(est.yaw), math.sin(est.yaw)
            v = pv["MPC_VEL_MANUAL"]
            horizontal = dict(vel_n_mps=v * (c * fwd - sn * right), vel_e_mps=v * (sn * fwd + c * right))
        return Guidance(True, z_up_mps=up, z_down_mps=dn, z_gain=kz, speed_max_mps=pv["MPC_VEL_MANUAL"],
                        **vertical, **yaw, **horizontal)

    # -- the battery failsafe: PX4's levels and COM_LOW_BAT_ACT --

    def _next_battery_threshold(self, pv: ParamValues) -> float:
        """The remaining fraction below which the next level begins (-inf after the last)."""
        thresholds = {BatteryLevel.OK: pv["BAT_LOW_THR"], BatteryLevel.LOW: pv["BAT_CRIT_THR"],
                      BatteryLevel.CRITICAL: pv["BAT_EMERGEN_THR"]}
        return thresholds.get(self.battery_level, -math.inf)

    def _battery_failsafe(self, now: float, est: Estimate, pv: ParamValues, remaining: float) -> None:
        level = (BatteryLevel.EMERGENCY if remaining < pv["BAT_EMERGEN_THR"] else
                 BatteryLevel.CRITICAL if remaining < pv["BAT_CRIT_THR"] else
                 BatteryLevel.LOW if remaining < pv["BAT_LOW_THR"] else BatteryLevel.OK)
        if level <= self.battery_level:
            return                                     # levels only rise (a sagging pack recovers a little)
        self.battery_level = level
        action = int(pv["COM_LOW_BAT_ACT"])
        flying = self.armed and not self.landed
        if level is BatteryLevel.LOW:
            self.notify(now, Severity.WARNING, "Low battery level! Return advised")
        elif level is BatteryLevel.CRITICAL:
            if flying and action == 2:
                self.notify(now, Severity.CRITICAL, "Critical battery level! Landing")
                self._enter(FlightMode.LAND, now, est)
            elif flying and action == 3:
                self.notify(now, Severity.CRITICAL, "Critical battery level! Executing RTL")
                self._enter(FlightMode.RTL, now, est)
            else:
                self.notify(now, Severity.CRITICAL, "Critical battery level! Landing advised")
        else:
            if flying and action in (2, 3):
                self.notify(now, Severity.EMERGENCY, "Emergency battery level! Landing immediately")
                self._enter(FlightMode.LAND, now, est)
            else:
                self.notify(now, Severity.EMERGENCY, "Emergency battery level! Land now")

    # -- where things are: home, the geofence, rally points, DO_ORBIT --

    def _place_command(self, command: Command, now: float, est: Estimate) -> CommandResult:
        if isinstance(command, UseGeofence):
            self.fence.set_fence(self._valid_areas(command.fence, now, est), now)
            return CommandResult(Result.ACCEPTED)
        if isinstance(command, UseRallyPoints):
            self.rally_points = tuple(command.points)
            return CommandResult(Result.ACCEPTED)
        if isinstance(command, SetHome):
            home = (est.x, est.y, est.z) if command.position_ned_m is None else command.position_ned_m
            if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in home):
                return CommandResult(Result.DENIED, "Set home rejected: position must be finite")
            self.home_ned_m = tuple(float(v) for v in home)
            self.fence.next_check_s = now                 # the limits count from the new home
            return CommandResult(Result.ACCEPTED)
        return self._orbit_command(command, now, est)

    def _orbit_command(self, command: OrbitCommand, now: float, est: Estimate) -> CommandResult:
        """PX4's commander switches to nav state ORBIT; FlightTaskOrbit takes the parameters."""
        if not self.armed or self.landed:
            return CommandResult(Result.TEMPORARILY_REJECTED, "Orbit rejected: not flying")
        current = self.orbit if self.mode is FlightMode.ORBIT else None
        orbit = apply_orbit(command, current, est.x, est.y, est.z, est.yaw, self.params.values())
        if isinstance(orbit, str):
            return CommandResult(Result.DENIED, orbit)
        self.orbit = orbit
        self._enter(FlightMode.ORBIT, now, est)
        return CommandResult(Result.ACCEPTED)

    def _valid_areas(self, fence: Geofence, now: float, est: Estimate) -> Geofence:
        """As PX4's Geofence::_updateFence: an area home does not satisfy is discarded, and
        so is one the vehicle would breach at once when flying with a GF_ACTION."""
        kept = areas_containing(fence, self.home_ned_m[0], self.home_ned_m[1])
        if kept != fence:
            self.notify(now, Severity.CRITICAL, "Geofence invalid, doesn't contain Home position")
        if not self.landed and int(self.params.values()["GF_ACTION"]) != GeofenceAction.NONE:
            here = areas_containing(kept, est.x, est.y)
            if here != kept:
                self.notify(now, Severity.CRITICAL, "Geofence invalid, doesn't contain current vehicle position")
            kept = here
        return kept

    @property
    def orbit_status(self) -> OrbitStatus | None:
        return self.orbit.status if self.mode is FlightMode.ORBIT and self.orbit is not None else None

    def _choose_rtl_destination(self, est: Estimate) -> None:
        home_n, home_e, _ = self.home_ned_m
        self._rtl_dest = rtl_destination(est.x, est.y, home_n, home_e, self.rally_points,
                                         int(self.params.values()["RTL_TYPE"]))

    def _geofence_check(self, now: float, est: Estimate, pv: ParamValues) -> None:
        """PX4's geofence check while armed and GF_ACTION is not 0, at most every
        CHECK_PERIOD_S (vehicle.geofence.FenceMonitor says when next); a breach acts
        once, when it begins, as PX4's failsafe (fromGfActParam) does."""
        action = GeofenceAction(int(pv["GF_ACTION"]))
        if not self.armed or action is GeofenceAction.NONE:
            self.fence.next_check_s = math.inf
            self.fence.breached = ()
            self._fence_pv = None                          # check at once when armed again
            return
        if now < self.fence.next_check_s and pv is self._fence_pv:
            return
        self._fence_pv = pv
        limits = FenceLimits(pv["GF_MAX_HOR_DIST"], pv["GF_MAX_VER_DIST"])
        began = self.fence.check(now, est.x, est.y, est.z, limits, self.home_ned_m,
                                 pv["MPC_XY_VEL_MAX"], max(pv["MPC_Z_VEL_MAX_UP"], pv["MPC_Z_VEL_MAX_DN"]))
        if self.landed:
            self.fence.next_check_s = max(self.fence.next_check_s, now + CHECK_PERIOD_S)
        for breach in began:
            self.notify(now, Severity.CRITICAL, breach.value)
        if not began or self.landed or action is GeofenceAction.WARNING:
            return
        if action is GeofenceAction.TERMINATE:
            self.notify(now, Severity.EMERGENCY, "Failsafe activated: flight termination")
            self._disarm(now, "Flight termination: motors off")
            return
        target = {GeofenceAction.HOLD: FlightMode.HOLD, GeofenceAction.RETURN: FlightMode.RTL,
                  GeofenceAction.LAND: FlightMode.LAND}[action]
        self.notify(now, Severity.WARNING, f"Failsafe activated: switching to {target.name}")
        self._enter(target, now, est)              # HOLD again stops a reposition where the vehicle is
