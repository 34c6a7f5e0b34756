"""Flight modes with PX4 semantics: arming, takeoff, hold, offboard, land, RTL.

A state machine over simulated time. ``submit(command, now, est)`` decides a
command at once with PX4's answers: a command refused because of the
vehicle's state (arming in LAND, disarming in the air, OFFBOARD without a
stream) is TEMPORARILY_REJECTED, as PX4's Commander answers; a command with
an unusable value is DENIED; ``update(now, est, dt)`` runs once per control step and
returns the controller's :class:`Reference`, or ``None`` when the rotors
should idle (armed on the ground) or stop (disarmed). It never touches the
plant; the simulator feeds it the estimate and applies what it returns.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from vehicle.control import Estimate, Reference, wrap_pi
from vehicle.interface import (
    Arm,
    Command,
    CommandResult,
    Disarm,
    Event,
    FlightMode,
    Land,
    LandedState,
    Result,
    ReturnToLaunch,
    SetMode,
    Setpoint,
    SetpointCommand,
    SetpointFrame,
    Severity,
    Takeoff,
)
from vehicle.params import ParameterStore, ParamValues

# A vehicle with its skids this close to the ground, this slow, this long, has landed.
_GROUND_TOL_M = 0.01
_LANDED_SPEED_MPS = 0.15
_LANDED_TIME_S = 0.3
_TAKEOFF_DETECT_ALT_M = 0.1
TAKEOFF_DETECT_ALT_M = _TAKEOFF_DETECT_ALT_M   # for callers that skip quiescent vehicles
# OFFBOARD needs setpoints faster than 2 Hz: the newest must be this fresh.
_OFFBOARD_STREAM_MAX_AGE_S = 0.5
# Velocity commands move the altitude reference; it never runs further than
# this from the vehicle (no wind-up against a limit).
_Z_REF_LEAD_MAX_M = 1.0
_Z_REF_BELOW_GROUND_M = 0.3
_YAW_REF_LEAD_MAX_RAD = 0.5


@dataclass(frozen=True, slots=True)
class _NedSetpoint:
    """A validated setpoint turned into local NED at the instant it arrived."""

    position_m: tuple[float | None, float | None, float | None]
    velocity_mps: tuple[float | None, float | None, float | None]
    yaw_rad: float | None
    yaw_rate_radps: float | None
    original: Setpoint


class FlightModes:
    def __init__(self, params: ParameterStore) -> None:
        self.params = params
        self.armed = False
        self.mode = FlightMode.HOLD
        self.landed = True
        self.landed_state = LandedState.ON_GROUND
        self.events: list[Event] = []
        self.commands_rejected = 0
        self.setpoints_rejected = 0
        self._setpoint: _NedSetpoint | None = None
        self._setpoint_time_s = -math.inf
        self._landed_since_s: float | None = 0.0
        self._armed_since_s = 0.0
        self._took_off_since_arming = False
        # references the modes shape over time
        self._hold_n = 0.0
        self._hold_e = 0.0
        self._hold_z = 0.0
        self._yaw_ref = 0.0
        self._z_ref = 0.0
        self._takeoff_alt_m = 0.0
        self._rtl_phase = "climb"
        self._rtl_z = 0.0
        self._initialized = False

    # ---------------------------------------------------------------- commands

    def submit(self, command: Command, now: float, est: Estimate) -> CommandResult:
        if isinstance(command, SetpointCommand):
            return self._accept_setpoint(command.setpoint, now, est)
        result = self._decide(command, now, est)
        if not result.accepted:
            self.commands_rejected += 1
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
        if isinstance(command, SetMode):
            mode = command.mode
            if mode is FlightMode.OFFBOARD and not self._stream_ok(now, pv):
                return CommandResult(Result.TEMPORARILY_REJECTED,
                                     "Offboard denied: stream setpoints (> 2 Hz) before switching")
            if mode is FlightMode.TAKEOFF:
                self._takeoff_alt_m = pv["MIS_TAKEOFF_ALT"]
            if mode is not self.mode:
                self._enter(mode, now, est)
            return CommandResult(Result.ACCEPTED)
        return CommandResult(Result.UNSUPPORTED, f"unsupported command {type(command).__name__}")

    def _accept_setpoint(self, sp: Setpoint, now: float, est: Estimate) -> CommandResult:
        reason = self._check_values(sp)
        ned = None if reason else self._to_ned(sp, est)
        reason = reason or self._check_limits(sp, ned)
        if reason:
            self.setpoints_rejected += 1
            return CommandResult(Result.DENIED, reason)
        self._setpoint = ned
        self._setpoint_time_s = now
        return CommandResult(Result.ACCEPTED)

    @staticmethod
    def _check_values(sp: Setpoint) -> str:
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

    def _check_limits(self, sp: Setpoint, ned: _NedSetpoint) -> str:
        """Why a setpoint of finite values (as sent, and in NED) is beyond a limit, or ''."""
        pv = self.params.values()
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

    @staticmethod
    def _to_ned(sp: Setpoint, est: Estimate) -> _NedSetpoint:
        if sp.frame is SetpointFrame.LOCAL_NED:
            return _NedSetpoint(sp.position_m, sp.velocity_mps, sp.yaw_rad, sp.yaw_rate_radps, sp)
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
        return _NedSetpoint((pn, pe, pz), (vn, ve, sp.velocity_mps[2]), yaw, sp.yaw_rate_radps, sp)

    def _stream_ok(self, now: float, pv: ParamValues) -> bool:
        return now - self._setpoint_time_s <= min(_OFFBOARD_STREAM_MAX_AGE_S, pv["COM_OF_LOSS_T"])

    @property
    def quiescent(self) -> bool:
        """True when update() changes nothing for as long as the vehicle stays on the
        ground (z above -_TAKEOFF_DETECT_ALT_M) and no command arrives: disarmed,
        landed, and not in OFFBOARD (whose stream timeout is a timer). A swarm skips
        such vehicles' modes, which is what makes a thousand idle vehicles cheap."""
        return (self._initialized and not self.armed and self.landed
                and self.mode is not FlightMode.OFFBOARD and self.landed_state is LandedState.ON_GROUND)

    # ---------------------------------------------------------------- transitions

    def notify(self, now: float, severity: Severity, text: str) -> None:
        """Queue an operator message (STATUSTEXT material)."""
        self.events.append(Event(now, severity, text))

    @property
    def active_setpoint(self) -> Setpoint | None:
        """The last accepted external setpoint, as it was sent."""
        return None if self._setpoint is None else self._setpoint.original

    def _arm(self, now: float, est: Estimate) -> None:
        self.armed = True
        self._armed_since_s = now
        self._took_off_since_arming = False
        self._capture_hold(est)
        self._z_ref = est.z
        self.notify(now, Severity.INFO, "Armed")

    def _disarm(self, now: float, why: str) -> None:
        self.armed = False
        self.notify(now, Severity.INFO, why)

    def _capture_hold(self, est: Estimate) -> None:
        self._hold_n, self._hold_e, self._hold_z = est.x, est.y, est.z
        self._yaw_ref = est.yaw

    def _enter(self, mode: FlightMode, now: float, est: Estimate) -> None:
        previous = self.mode
        self.mode = mode
        if mode in (FlightMode.HOLD, FlightMode.POSCTL, FlightMode.TAKEOFF, FlightMode.LAND):
            self._capture_hold(est)
            if self.landed:
                self._z_ref = est.z
        if mode is FlightMode.RTL:
            # PX4: return at RTL_RETURN_ALT, or higher if already higher
            self._rtl_phase = "climb"
            self._rtl_z = min(-self.params.values()["RTL_RETURN_ALT"], est.z)
            self._yaw_ref = est.yaw
            if self.landed:
                self._z_ref = est.z
        if previous is not mode:
            self.notify(now, Severity.INFO, f"Mode {mode.name}")

    # ---------------------------------------------------------------- per control step

    def update(self, now: float, est: Estimate, dt: float) -> Reference | None:
        pv = self.params.values()
        if not self._initialized:
            self._capture_hold(est)
            self._z_ref = est.z
            self._initialized = True
        self._detect_landing(now, est, pv)
        if self.mode is FlightMode.OFFBOARD and now - self._setpoint_time_s > pv["COM_OF_LOSS_T"]:
            self._enter(FlightMode.HOLD, now, est)
            self.notify(now, Severity.WARNING, "Failsafe: offboard lost, switching to HOLD")
        if not self.armed:
            self.landed_state = LandedState.ON_GROUND if self.landed else LandedState.IN_AIR
            return None
        ref = self._reference(now, est, dt, pv)
        self.landed_state = self._landed_state()
        return ref

    def _detect_landing(self, now: float, est: Estimate, pv: ParamValues) -> None:
        on_ground = est.z >= -_GROUND_TOL_M and abs(est.vz) < _LANDED_SPEED_MPS
        if self.landed:
            if est.z < -_TAKEOFF_DETECT_ALT_M:
                self.landed = False
                self._landed_since_s = None
                if self.armed:
                    self._took_off_since_arming = True
                    self.notify(now, Severity.INFO, "Takeoff detected")
            elif self.armed:
                delay = pv["COM_DISARM_LAND"] if self._took_off_since_arming else pv["COM_DISARM_PRFLT"]
                landed_at = now if self._landed_since_s is None else self._landed_since_s
                since = max(landed_at, self._armed_since_s)
                if delay >= 0.0 and now - since >= delay:
                    self._disarm(now, "Disarmed by auto disarm on the ground")
            return
        if on_ground:
            if self._landed_since_s is None:
                self._landed_since_s = now
            if now - self._landed_since_s >= _LANDED_TIME_S:
                self.landed = True
                self._landed_since_s = now
                self.notify(now, Severity.INFO, "Landing detected")
                self._capture_hold(est)
        else:
            self._landed_since_s = None

    def _landed_state(self) -> LandedState:
        if self.landed:
            return LandedState.ON_GROUND
        if self.mode is FlightMode.TAKEOFF:
            return LandedState.TAKEOFF
        if self.mode is FlightMode.LAND or (self.mode is FlightMode.RTL and self._rtl_phase == "land"):
            return LandedState.LANDING
        return LandedState.IN_AIR

    # -- reference shaping: the controller tracks these --

    def _ramp_z(self, target_z: float, up_mps: float, down_mps: float, dt: float, gain: float) -> float:
        """Move the altitude reference towards target_z at a limited, smoothly ending rate."""
        err = target_z - self._z_ref
        rate = gain * err
        rate = max(-up_mps, min(down_mps, rate))
        self._z_ref += rate * dt
        return rate

    def _slew_yaw(self, target: float, rate_max: float, dt: float) -> float:
        err = wrap_pi(target - self._yaw_ref)
        step = max(-rate_max * dt, min(rate_max * dt, err))
        self._yaw_ref = wrap_pi(self._yaw_ref + step)
        return step / dt

    def _reference(self, now: float, est: Estimate, dt: float, pv: ParamValues) -> Reference | None:
        mode = self.mode
        up, dn, kz = pv["MPC_Z_VEL_MAX_UP"], pv["MPC_Z_VEL_MAX_DN"], pv["MQ_Z_P"]
        cruise = pv["MPC_XY_CRUISE"]
        yaw_auto = pv.yaw_rate_auto_radps
        if mode is FlightMode.TAKEOFF:
            target = -self._takeoff_alt_m
            vz = self._ramp_z(target, pv["MPC_TKO_SPEED"], dn, dt, kz)
            if -est.z >= self._takeoff_alt_m - 0.1 and abs(self._z_ref - target) < 0.05:
                self._enter(FlightMode.HOLD, now, est)
                self._hold_z = target
            return Reference(z_ref=self._z_ref, vz_ref=vz, pos_n=self._hold_n, pos_e=self._hold_e,
                             yaw_ref=self._yaw_ref, speed_max=cruise)
        if self.landed and mode is not FlightMode.OFFBOARD:
            self._z_ref = est.z
            return None                                  # idle on the ground
        if mode in (FlightMode.HOLD, FlightMode.POSCTL):
            vz = self._ramp_z(self._hold_z, up, dn, dt, kz)
            return Reference(z_ref=self._z_ref, vz_ref=vz, pos_n=self._hold_n, pos_e=self._hold_e,
                             yaw_ref=self._yaw_ref, speed_max=cruise)
        if mode is FlightMode.LAND:
            return self._descend(dt, pv["MPC_LAND_SPEED"], cruise)
        if mode is FlightMode.RTL:
            return self._rtl(now, est, dt, pv)
        return self._offboard(est, dt, pv)

    def _descend(self, dt: float, speed: float, cruise: float) -> Reference:
        self._z_ref = min(self._z_ref + speed * dt, _Z_REF_BELOW_GROUND_M)
        return Reference(z_ref=self._z_ref, vz_ref=speed, pos_n=self._hold_n, pos_e=self._hold_e,
                         yaw_ref=self._yaw_ref, speed_max=cruise)

    def _rtl(self, now: float, est: Estimate, dt: float, pv: ParamValues) -> Reference:
        up, dn, kz, cruise = pv["MPC_Z_VEL_MAX_UP"], pv["MPC_Z_VEL_MAX_DN"], pv["MQ_Z_P"], pv["MPC_XY_CRUISE"]
        return_z = self._rtl_z
        if self._rtl_phase == "climb":
            vz = self._ramp_z(return_z, up, dn, dt, kz)
            if est.z <= return_z + 0.2:
                self._rtl_phase = "return"
                self.notify(now, Severity.INFO, "RTL: returning home")
            return Reference(z_ref=self._z_ref, vz_ref=vz, pos_n=self._hold_n, pos_e=self._hold_e,
                             yaw_ref=self._yaw_ref, speed_max=cruise)
        if self._rtl_phase == "return":
            vz = self._ramp_z(return_z, up, dn, dt, kz)
            if math.hypot(est.x, est.y) < 0.3 and math.hypot(est.vx, est.vy) < 0.3:
                self._rtl_phase = "land"
                self._hold_n, self._hold_e = 0.0, 0.0
                self.notify(now, Severity.INFO, "RTL: landing at home")
            return Reference(z_ref=self._z_ref, vz_ref=vz, pos_n=0.0, pos_e=0.0,
                             yaw_ref=self._yaw_ref, speed_max=cruise)
        return self._descend(dt, pv["MPC_LAND_SPEED"], cruise)

    def _offboard(self, est: Estimate, dt: float, pv: ParamValues) -> Reference | None:
        sp = self._setpoint
        assert sp is not None                        # OFFBOARD is entered only with a stream
        pn, pe, pz = sp.position_m
        vn, ve, vz = sp.velocity_mps
        # on the ground, OFFBOARD idles until the setpoint asks to climb
        if self.landed and not ((pz is not None and pz < -_TAKEOFF_DETECT_ALT_M) or (vz is not None and vz < -0.1)):
            self._z_ref = est.z
            self._capture_hold(est)
            return None
        up, dn, kz = pv["MPC_Z_VEL_MAX_UP"], pv["MPC_Z_VEL_MAX_DN"], pv["MQ_Z_P"]
        # vertical
        if pz is not None:
            vz_ref = self._ramp_z(pz, up, dn, dt, kz) + (vz or 0.0)
            self._hold_z = pz
        elif vz is not None:
            self._z_ref = min(max(self._z_ref + vz * dt, est.z - _Z_REF_LEAD_MAX_M), est.z + _Z_REF_LEAD_MAX_M)
            self._z_ref = min(self._z_ref, _Z_REF_BELOW_GROUND_M)
            self._hold_z = self._z_ref
            vz_ref = vz
        else:
            vz_ref = self._ramp_z(self._hold_z, up, dn, dt, kz)
        # horizontal, per axis: position, else velocity, else hold
        if pn is None and vn is None:
            pn = self._hold_n
        else:
            self._hold_n = est.x if pn is None else pn
        if pe is None and ve is None:
            pe = self._hold_e
        else:
            self._hold_e = est.y if pe is None else pe
        # yaw
        if sp.yaw_rad is not None:
            yaw_rate = self._slew_yaw(sp.yaw_rad, pv.yaw_rate_auto_radps, dt)
        elif sp.yaw_rate_radps is not None:
            yaw_rate = sp.yaw_rate_radps
            lead = wrap_pi(self._yaw_ref + yaw_rate * dt - est.yaw)
            lead = max(-_YAW_REF_LEAD_MAX_RAD, min(_YAW_REF_LEAD_MAX_RAD, lead))
            self._yaw_ref = wrap_pi(est.yaw + lead)
        else:
            yaw_rate = 0.0
        return Reference(z_ref=self._z_ref, vz_ref=vz_ref, vel_n=vn or 0.0, vel_e=ve or 0.0,
                         pos_n=math.nan if pn is None else pn, pos_e=math.nan if pe is None else pe,
                         yaw_ref=self._yaw_ref, yaw_rate_ref=yaw_rate, speed_max=pv["MPC_XY_VEL_MAX"])
