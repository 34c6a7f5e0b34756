"""AUTO.MISSION: the mission executor, with the semantics of PX4's navigator.

The vehicle's mission (:class:`vehicle.plan.Plan`, a plan per vehicle) is
flown item by item. The executor holds no clock and no plant: at each
decision of the flight modes it is given the time and the estimate, and it
leaves a :class:`~vehicle.guidance.Guidance` (where the reference goes) and
the parts of a :class:`~vehicle.guidance.Watch` that end the current item (a
waypoint's acceptance radius, a hold timer, an altitude), so between items a
swarm pays nothing per step for it.

What it flies (PX4's mission.cpp / mission_block.cpp, multicopter):

* NAV_TAKEOFF: climb where the vehicle stands to the item's altitude at
  MPC_TKO_SPEED. A mission started on the ground whose first position item is
  no takeoff gets one, to the higher of MIS_TAKEOFF_ALT and the item's
  altitude, as PX4 inserts it.
* NAV_WAYPOINT: fly there at the mission speed (MPC_XY_CRUISE, or the last
  DO_CHANGE_SPEED), heading towards it (PX4's MPC_YAW_MODE 0) or at param4's
  yaw when given; reached within param2 metres horizontally (0: NAV_ACC_RAD)
  and NAV_MC_ALT_RAD vertically; then hold param1 seconds.
* NAV_LOITER_TIME (param1 s) and NAV_LOITER_UNLIM (until the operator moves
  the mission on); NAV_DELAY (param1 s, where the vehicle is).
* NAV_LAND: fly to the position at the current altitude, then descend at
  MPC_LAND_SPEED; the mission ends landed. NAV_RETURN_TO_LAUNCH: hands over to
  RTL.
* DO_CHANGE_SPEED (param2 m/s; -1 keeps, -2 back to cruise), DO_JUMP (param1
  the item, param2 how many times; PX4 counts the jumps taken per item and
  resets the counts when a new mission arrives or a finished one restarts),
  CONDITION_YAW (param1 deg, param3 direction, param4 1 relative).
* Items PX4 stores but does not fly in simulation (camera, gimbal, ROI,
  servo, land start) are passed over.

Frames: the plan holds latitude/longitude with an AMSL or above-home altitude
(the GLOBAL and GLOBAL_RELATIVE_ALT frames and their _INT forms); the executor
flies in local NED. Where home is on the globe is the outside world's
knowledge (the MAVLink bridge's home position), so a :class:`LocalFrame` is
given to the executor; without one a mission is refused ("no home position"),
as PX4 refuses one without a home.

Progress (:class:`MissionProgress`) goes into every snapshot: the current
item, the MAVLink mission state and the items reached, which the bridge turns
into MISSION_CURRENT and MISSION_ITEM_REACHED.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

from vehicle.control import Estimate, wrap_pi
from vehicle.guidance import Guidance, YawLaw, ZLaw
from vehicle.interface import MissionProgress, MissionState, Severity
from vehicle.params import ParamValues
from vehicle.plan import AltitudeReference, GeoPoint, Plan, PlanItem, PlanKind, PlanStore


class Cmd(enum.IntEnum):
    """The MAV_CMD numbers the executor acts on (MAVLink's common.xml)."""

    NAV_WAYPOINT = 16
    NAV_LOITER_UNLIM = 17
    NAV_LOITER_TIME = 19
    NAV_RETURN_TO_LAUNCH = 20
    NAV_LAND = 21
    NAV_TAKEOFF = 22
    NAV_DELAY = 93
    CONDITION_YAW = 115
    DO_JUMP = 177
    DO_CHANGE_SPEED = 178


# Stored, not flown here (PX4 executes them on payloads a simulation lacks).
PASSED_OVER = frozenset({
    183,            # DO_SET_SERVO
    187,            # DO_SET_ACTUATOR
    189,            # DO_LAND_START (a marker for RTL's mission landing)
    195, 196, 197, 201,   # DO_SET_ROI_LOCATION, _WPNEXT_OFFSET, _NONE, DO_SET_ROI
    80,             # NAV_ROI
    203, 204, 205,  # DO_DIGICAM_CONTROL, DO_MOUNT_CONFIGURE, DO_MOUNT_CONTROL
    206, 214, 260,  # DO_SET_CAM_TRIGG_DIST, _INTERVAL, OBLIQUE_SURVEY
    2000, 2001, 2500, 2501, 530, 531, 532, 533, 200,   # image/video capture, camera mode/zoom/focus/source, video
    1000, 1001,     # DO_GIMBAL_MANAGER_PITCHYAW, _CONFIGURE
    2003,           # DO_TRIGGER_CONTROL
    3000,           # DO_VTOL_TRANSITION (a multicopter stays one)
})
EXECUTED = frozenset(int(c) for c in Cmd)
_POSITION_ITEMS = frozenset({Cmd.NAV_WAYPOINT, Cmd.NAV_LOITER_UNLIM, Cmd.NAV_LOITER_TIME, Cmd.NAV_LAND,
                             Cmd.NAV_TAKEOFF})

# A takeoff is done this close to its altitude with the reference settled (as TAKEOFF mode).
_TAKEOFF_ALT_TOL_M = 0.1
_TAKEOFF_REF_TOL_M = 0.05
# Vertical and yaw acceptance poll at this period once the vehicle is inside the radius.
_CHECK_PERIOD_S = 0.1
_YAW_ACCEPT_RAD = math.radians(12.0)    # PX4's MIS_YAW_ERR default
_HEADING_MIN_DIST_M = 1.0               # nearer than this a waypoint sets no heading
_MAX_ITEMS_PER_DECISION = 2000          # DO items and jumps in one decision: bounded


class MissionPhase(enum.Enum):
    """What the executor is doing with the current item."""

    IDLE = "idle"                 # not started (or paused before its first decision)
    TAKEOFF = "takeoff"           # a takeoff item, or the takeoff PX4 inserts on the ground
    TRAVEL = "travel"             # towards the item's position
    HOLD = "hold"                 # at the item for a time (hold, loiter time, delay)
    LOITER = "loiter"             # at the item until the operator moves on (loiter unlimited)
    YAW = "yaw"                   # turning (CONDITION_YAW)
    LAND = "land"                 # descending on a land item
    DONE = "done"                 # mission complete: loitering, or landed


class MissionAction(enum.Enum):
    """What the flight modes must do after a decision of the executor."""

    NONE = "none"
    RTL = "rtl"                   # a NAV_RETURN_TO_LAUNCH item: enter RTL
    HOLD = "hold"                 # the mission became unflyable under the vehicle: hold


REACHED_KEPT = 16       # MissionProgress.reached: the newest items reached


class LocalFrame(Protocol):
    """Where home is on the globe: a plan's position in local NED metres from home."""

    def ned_m(self, point: GeoPoint) -> tuple[float, float, float]:
        ...


@dataclass(frozen=True, slots=True)
class _Target:
    n_m: float
    e_m: float
    d_m: float


def _altitude_above_home_m(p: GeoPoint, frame: LocalFrame) -> float:
    return p.alt_m if p.alt_ref is AltitudeReference.ABOVE_HOME else -frame.ned_m(p)[2]


def acceptance_radius_m(item: PlanItem, pv: ParamValues) -> float:
    """A waypoint's param2, or NAV_ACC_RAD when it is 0 or not a positive number."""
    r = item.params[1]
    return r if math.isfinite(r) and r > 0.0 else pv["NAV_ACC_RAD"]


def mission_feasible(plan: Plan, *, landed: bool, pv: ParamValues, frame: LocalFrame | None) -> str | None:
    """Why this mission cannot be flown, in PX4's words, or None if it can.

    PX4's FeasibilityChecker for a multicopter: unsupported items, a mission
    that starts with a landing while landed, a takeoff too low or not first,
    the first waypoint further than MIS_DIST_1WP from home, MIS_TKO_LAND_REQ;
    and ours: a DO_JUMP to an item that does not exist, a position beyond
    MQ_POS_MAX or MQ_ALT_MAX. Callable by anyone (pre-arm checks, a GCS bridge)."""
    items = plan.items
    if not items:
        return "Mission rejected: no mission"
    if frame is None:
        return "Mission rejected: no home position"
    found_position = has_takeoff = has_land = False
    first_wp_checked = False
    for i, item in enumerate(items):
        cmd, label = item.command, i + 1
        if cmd not in EXECUTED and cmd not in PASSED_OVER:
            return f"Mission rejected: item {label}: unsupported cmd: {cmd}"
        if i == 0 and cmd == Cmd.NAV_LAND and landed:
            return "Mission rejected: starts with landing"
        if cmd in _POSITION_ITEMS and item.position is None:
            return f"Mission rejected: item {label}: no position"
        if cmd == Cmd.DO_JUMP:
            target = item.params[0]
            if not (math.isfinite(target) and target == int(target) and 0 <= target < len(items)) or target == i:
                return f"Mission rejected: item {label}: DO_JUMP to item {target:g} is not possible"
            if not (math.isfinite(item.params[1]) and item.params[1] >= 0):
                return f"Mission rejected: item {label}: DO_JUMP repeat count {item.params[1]:g}"
        if cmd == Cmd.NAV_TAKEOFF:
            assert item.position is not None
            alt = _altitude_above_home_m(item.position, frame)
            radius = acceptance_radius_m(item, pv)
            if alt - 1.0 < radius:
                return f"Mission rejected: Takeoff altitude too low! Minimum: {radius + 1.0:.1f} m"
            if found_position:
                return "Mission rejected: takeoff not first waypoint item"
            has_takeoff = True
        has_land |= cmd == Cmd.NAV_LAND
        if item.position is not None and cmd in _POSITION_ITEMS:
            found_position = True
            n, e, d = frame.ned_m(item.position)
            if not first_wp_checked:
                first_wp_checked = True
                dist, limit = math.hypot(n, e), pv["MIS_DIST_1WP"]
                if limit > 0.0 and dist >= limit:
                    return f"First waypoint too far away: {int(dist)}m, {int(limit)} max"
            if math.hypot(n, e) > pv["MQ_POS_MAX"]:
                return f"Mission rejected: item {label} is {math.hypot(n, e):.0f} m from home > MQ_POS_MAX"
            if -d > pv["MQ_ALT_MAX"]:
                return f"Mission rejected: item {label} at {-d:.0f} m above home > MQ_ALT_MAX"
    required = int(pv["MIS_TKO_LAND_REQ"])
    if required == 1 and not has_takeoff:
        return "Mission rejected: Takeoff waypoint required."
    if required == 2 and not has_land:
        return "Mission rejected: Landing waypoint/pattern required."
    if required == 3 and not (has_takeoff and has_land):
        return "Mission rejected: Takeoff or Landing item missing."
    if required == 4 and has_takeoff != has_land:
        return "Mission rejected: Add Landing item or remove Takeoff." if has_takeoff else \
            "Mission rejected: Add Takeoff item or remove Landing."
    return None


class MissionExecutor:
    """One vehicle's mission executor (see the module doc). ``notify(now, severity,
    text)`` queues an operator message. The flight modes call :meth:`start`,
    :meth:`resume`, :meth:`pause`, then at each decision in AUTO.MISSION
    :meth:`step`, :meth:`guidance` and :meth:`watch_fields`."""

    def __init__(self, plans: PlanStore, notify: Callable[[float, Severity, str], None]) -> None:
        self.plans = plans
        self._notify = notify
        self.frame: LocalFrame | None = None
        self.phase = MissionPhase.IDLE
        self.started = False          # started since the mission arrived (paused counts)
        self.finished = False
        self.in_mission_mode = False
        self._items: tuple[PlanItem, ...] = ()
        self._seen_version = -1
        self._seq = 0
        self._last_seq: int | None = None
        self._jumps: dict[int, int] = {}
        self._speed_mps: float | None = None
        self._target: _Target | None = None
        self._yaw_rad = math.nan          # the item's heading (NaN: keep)
        self._until_s = math.inf
        self._radius_m = 0.0
        self._takeoff_alt_m = 0.0
        self._inserted_takeoff = False
        self._reached: tuple[int, ...] = ()
        self._reached_count = 0
        self.feasibility: str | None = "Mission rejected: no mission"
        self._now_s = 0.0               # the last decision's time (the watch's poll timers)
        self._progress = MissionProgress()
        self.moving_current = False     # True while the executor itself moves the current item

    def set_local_frame(self, frame: LocalFrame) -> None:
        """Where home is on the globe (the outside world knows; see the module doc)."""
        self.frame = frame

    # ---- progress ----------------------------------------------------------

    @property
    def progress(self) -> MissionProgress:
        """What the snapshot carries (rebuilt only when something in it changed)."""
        mission = self.plans.get(PlanKind.MISSION)
        total = len(mission.items)
        if not total:
            state = MissionState.NO_MISSION
        elif self.finished:
            state = MissionState.COMPLETE
        elif not self.started:
            state = MissionState.NOT_STARTED
        elif self.in_mission_mode:
            state = MissionState.ACTIVE
        else:
            state = MissionState.PAUSED
        p = self._progress
        if (p.current_seq, p.total, p.state, p.in_mission_mode, p.reached_count) != (
                mission.current_seq, total, state, self.in_mission_mode, self._reached_count):
            p = self._progress = MissionProgress(mission.current_seq, total, state, self.in_mission_mode,
                                                 self._reached, self._reached_count)
        return p

    def feasible(self, landed: bool, pv: ParamValues) -> str | None:
        """:func:`mission_feasible` of the vehicle's mission now."""
        return mission_feasible(self.plans.get(PlanKind.MISSION), landed=landed, pv=pv, frame=self.frame)

    # ---- the plan changing under us ------------------------------------------

    def plan_changed(self, now: float, landed: bool, pv: ParamValues, est: Estimate) -> MissionAction:
        """Called at each decision: a new mission (an upload) is checked and its jump
        counts reset; a current item moved by the operator (or a new mission under a
        running one) is flown to."""
        if self.plans.version == self._seen_version:
            return MissionAction.NONE
        self._seen_version = self.plans.version
        mission = self.plans.get(PlanKind.MISSION)
        running = self.in_mission_mode and self.started
        moved = mission.current_seq != self._seq
        if mission.items != self._items:
            self._items = mission.items
            self._jumps = {}
            self.finished = False
            self.started = running and bool(mission.items)
            self.feasibility = self.feasible(landed, pv)
            if self.feasibility and mission.items:
                self._notify(now, Severity.CRITICAL, self.feasibility)
            if running and (self.feasibility or not mission.items):
                self.phase = MissionPhase.IDLE
                return MissionAction.NONE if landed else MissionAction.HOLD
            moved = True
        if moved:
            self.finished = False
            if running and mission.items:
                return self._go_to(mission.current_seq, now, est, pv, landed)
        self._seq = mission.current_seq
        return MissionAction.NONE

    # ---- mode changes ----------------------------------------------------------

    def start(self, now: float, est: Estimate, pv: ParamValues, landed: bool,
              first_seq: int | None = None, last_seq: int | None = None) -> str | None:
        """MAV_CMD_MISSION_START / entering AUTO.MISSION: why not, or None and running."""
        self.plan_changed(now, landed, pv, est)
        reason = self.feasibility = self.feasible(landed, pv)
        if reason:
            return reason
        mission = self.plans.get(PlanKind.MISSION)
        n = len(mission.items)
        if first_seq is not None and not 0 <= first_seq < n:
            return f"Mission start denied: item {first_seq} is not in the {n}-item mission"
        self._last_seq = last_seq if last_seq is not None and last_seq < n else None
        seq = mission.current_seq if first_seq is None else first_seq
        if self.finished and first_seq is None:
            seq = 0                     # PX4: a finished mission starts again from its beginning
            self._jumps = {}
        if seq == 0 or not self.started:
            self._speed_mps = None      # a fresh start flies at the cruise speed
        self.finished = False
        self.started = True
        self.in_mission_mode = True
        self.phase = MissionPhase.IDLE
        self._set_current(seq)
        return None

    def pause(self) -> None:
        """Another mode took over (HOLD pauses; the current item stays current)."""
        self.in_mission_mode = False
        if not self.finished:
            self.phase = MissionPhase.IDLE

    # ---- a decision in AUTO.MISSION ---------------------------------------------

    def step(self, now: float, est: Estimate, z_ref: float, pv: ParamValues, landed: bool) -> MissionAction:
        """Whether the current item is done; if so, on to the next (DO items at once)."""
        self._now_s = now
        action = self.plan_changed(now, landed, pv, est)
        if action is not MissionAction.NONE:
            return action
        phase, t = self.phase, self._target
        if phase is MissionPhase.IDLE:
            if self.finished or not self.plans.get(PlanKind.MISSION).items:
                return MissionAction.NONE
            return self._go_to(self._seq, now, est, pv, landed)
        if phase is MissionPhase.TAKEOFF:
            climbed = -est.z >= self._takeoff_alt_m - _TAKEOFF_ALT_TOL_M
            if climbed and abs(z_ref + self._takeoff_alt_m) < _TAKEOFF_REF_TOL_M:
                if self._inserted_takeoff:
                    self._inserted_takeoff = False
                    return self._go_to(self._seq, now, est, pv, landed=False)
                return self._item_done(now, est, pv)
        elif phase is MissionPhase.TRAVEL:
            assert t is not None
            near = math.hypot(est.x - t.n_m, est.y - t.e_m) < self._radius_m
            if near and abs(est.z - t.d_m) < pv["NAV_MC_ALT_RAD"]:
                return self._arrived(now, est, pv)
        elif phase is MissionPhase.HOLD:
            if now >= self._until_s:
                return self._item_done(now, est, pv)
        elif phase is MissionPhase.YAW:
            if abs(wrap_pi(est.yaw - self._yaw_rad)) < _YAW_ACCEPT_RAD:
                return self._item_done(now, est, pv)
        elif phase is MissionPhase.LAND:
            assert t is not None
            if landed:
                self._reach(self._seq)
                return self._finish(now, est, landed_at_end=True)
        return MissionAction.NONE

    def _arrived(self, now: float, est: Estimate, pv: ParamValues) -> MissionAction:
        item = self._items[self._seq]
        cmd = item.command
        if cmd == Cmd.NAV_LAND:
            self.phase = MissionPhase.LAND
            return MissionAction.NONE
        if cmd == Cmd.NAV_LOITER_UNLIM:
            self.phase = MissionPhase.LOITER
            return MissionAction.NONE
        hold_s = item.params[0]
        if math.isfinite(hold_s) and hold_s > 0.0 and cmd in (Cmd.NAV_WAYPOINT, Cmd.NAV_LOITER_TIME):
            self.phase = MissionPhase.HOLD
            self._until_s = now + hold_s
            return MissionAction.NONE
        return self._item_done(now, est, pv)

    def _item_done(self, now: float, est: Estimate, pv: ParamValues) -> MissionAction:
        self._reach(self._seq)
        return self._go_to(self._seq + 1, now, est, pv, landed=False)

    def _reach(self, seq: int) -> None:
        self._reached = (self._reached + (seq,))[-REACHED_KEPT:]
        self._reached_count += 1

    def _set_current(self, seq: int) -> None:
        self._seq = seq
        mission = self.plans.get(PlanKind.MISSION)
        if mission.current_seq != seq and 0 <= seq < len(mission.items):
            self.moving_current = True      # our own change: no new decision is due for it
            try:
                self.plans.set_current(seq)
            finally:
                self.moving_current = False
        self._seen_version = self.plans.version
        self._items = self.plans.get(PlanKind.MISSION).items

    def _finish(self, now: float, est: Estimate, *, landed_at_end: bool) -> MissionAction:
        self.finished = True
        self.phase = MissionPhase.DONE
        if landed_at_end:
            self._notify(now, Severity.INFO, "Mission finished, landed")
        else:
            if self._target is None:
                self._target = _Target(est.x, est.y, est.z)
            self._yaw_rad = math.nan
            self._notify(now, Severity.INFO, "Mission finished, loitering")
        return MissionAction.NONE

    def _go_to(self, seq: int, now: float, est: Estimate, pv: ParamValues, landed: bool) -> MissionAction:
        """Make item ``seq`` current and begin it; DO items are done at once."""
        items = self._items = self.plans.get(PlanKind.MISSION).items
        frame = self.frame
        for _ in range(_MAX_ITEMS_PER_DECISION):
            last = len(items) - 1 if self._last_seq is None else self._last_seq
            if seq > last:
                return self._finish(now, est, landed_at_end=False)
            self._set_current(seq)
            item = items[seq]
            cmd = item.command
            if cmd == Cmd.DO_JUMP:
                self._reach(seq)
                target, repeat = int(item.params[0]), int(item.params[1])
                done = self._jumps.get(seq, 0)
                if done < repeat:
                    self._jumps[seq] = done + 1
                    seq = target
                else:
                    seq += 1
                continue
            if cmd == Cmd.DO_CHANGE_SPEED:
                speed = item.params[1]
                if speed == -2.0:
                    self._speed_mps = None
                elif math.isfinite(speed) and 0.0 < speed <= pv["MPC_XY_VEL_MAX"]:
                    self._speed_mps = speed
                self._reach(seq)
                seq += 1
                continue
            if cmd in PASSED_OVER:
                self._reach(seq)
                seq += 1
                continue
            if cmd == Cmd.NAV_RETURN_TO_LAUNCH:
                self._reach(seq)
                self.finished = True
                self.phase = MissionPhase.DONE
                return MissionAction.RTL
            if cmd == Cmd.NAV_DELAY:
                self._target = _Target(est.x, est.y, est.z)          # where it is
                self.phase = MissionPhase.HOLD
                delay = item.params[0]
                self._until_s = now + (delay if math.isfinite(delay) and delay > 0.0 else 0.0)
                return MissionAction.NONE
            if cmd == Cmd.CONDITION_YAW:
                angle, direction, relative = math.radians(item.params[0]), item.params[2], item.params[3] == 1.0
                if relative:
                    angle = est.yaw + (-angle if direction == -1.0 else angle)
                self._yaw_rad = wrap_pi(angle)
                self._target = _Target(est.x, est.y, est.z)          # turning where it is
                self.phase = MissionPhase.YAW
                return MissionAction.NONE
            # a position item
            assert frame is not None and item.position is not None
            target = _Target(*frame.ned_m(item.position))
            self._radius_m = acceptance_radius_m(item, pv)
            if cmd == Cmd.NAV_TAKEOFF or landed:
                alt = -target.d_m
                self._inserted_takeoff = cmd != Cmd.NAV_TAKEOFF
                self._takeoff_alt_m = max(alt, pv["MIS_TAKEOFF_ALT"])
                if cmd == Cmd.NAV_TAKEOFF and alt < pv["MIS_TAKEOFF_ALT"]:
                    self._notify(now, Severity.WARNING,
                                 f"Using minimum takeoff altitude: {pv['MIS_TAKEOFF_ALT']:.2f} m")
                self._target = _Target(est.x, est.y, -self._takeoff_alt_m)
                self._yaw_rad = math.nan
                self.phase = MissionPhase.TAKEOFF
                return MissionAction.NONE
            if cmd == Cmd.NAV_LAND:
                target = _Target(target.n_m, target.e_m, est.z)     # PX4: over the spot first, then down
            yaw = item.params[3]
            if math.isfinite(yaw):
                self._yaw_rad = wrap_pi(math.radians(yaw))
            elif math.hypot(target.n_m - est.x, target.e_m - est.y) > _HEADING_MIN_DIST_M:
                self._yaw_rad = math.atan2(target.e_m - est.y, target.n_m - est.x)
            else:
                self._yaw_rad = math.nan
            self._target = target
            self.phase = MissionPhase.TRAVEL
            return MissionAction.NONE
        self._notify(now, Severity.CRITICAL, "Mission: too many jumps in a row, holding")
        return MissionAction.HOLD

    # ---- what the reference does until the next decision ------------------------------

    def guidance(self, est: Estimate, pv: ParamValues, landed: bool, cruise_mps: float) -> Guidance:
        t, phase = self._target, self.phase
        if t is None or phase is MissionPhase.IDLE or (landed and phase is not MissionPhase.TAKEOFF):
            return Guidance(flying=False) if landed else Guidance(
                True, ZLaw.RAMP, est.z, pv["MPC_Z_VEL_MAX_UP"], pv["MPC_Z_VEL_MAX_DN"], pv["MQ_Z_P"],
                pos_n_m=est.x, pos_e_m=est.y, speed_max_mps=cruise_mps)
        up, dn, kz = pv["MPC_Z_VEL_MAX_UP"], pv["MPC_Z_VEL_MAX_DN"], pv["MQ_Z_P"]
        yaw = dict(yaw_law=YawLaw.HOLD) if math.isnan(self._yaw_rad) else dict(
            yaw_law=YawLaw.SLEW, yaw_target_rad=self._yaw_rad, yaw_rate_radps=pv.yaw_rate_auto_radps)
        speed = self._speed_mps or cruise_mps
        at = dict(pos_n_m=t.n_m, pos_e_m=t.e_m, speed_max_mps=speed, **yaw)
        if phase is MissionPhase.TAKEOFF:
            return Guidance(True, ZLaw.RAMP, t.d_m, pv["MPC_TKO_SPEED"], dn, kz, **at)
        if phase is MissionPhase.LAND:
            return Guidance(True, ZLaw.DESCEND, vz_mps=pv["MPC_LAND_SPEED"], **at)
        return Guidance(True, ZLaw.RAMP, t.d_m, up, dn, kz, **at)

    def watch_fields(self, pv: ParamValues, est: Estimate) -> dict:
        """The Watch fields that end the current item (merged by the flight modes)."""
        phase, t = self.phase, self._target
        if phase is MissionPhase.TAKEOFF:
            return dict(z_at_most_m=-(self._takeoff_alt_m - _TAKEOFF_ALT_TOL_M), z_ref_within_m=_TAKEOFF_REF_TOL_M)
        if phase is MissionPhase.TRAVEL and t is not None:
            if math.hypot(est.x - t.n_m, est.y - t.e_m) < self._radius_m:
                return dict(at_s=self._now_s + _CHECK_PERIOD_S)       # inside: wait for the altitude
            return dict(near_radius_m=self._radius_m, near_speed_mps=math.inf)
        if phase is MissionPhase.HOLD:
            return dict(at_s=self._until_s)
        if phase is MissionPhase.YAW:
            return dict(at_s=self._now_s + _CHECK_PERIOD_S)
        return {}

    def landing(self) -> bool:
        return self.phase is MissionPhase.LAND

    def taking_off(self) -> bool:
        return self.phase is MissionPhase.TAKEOFF
