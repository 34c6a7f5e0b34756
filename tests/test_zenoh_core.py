"""The zenoh mirror's sans-I/O core, without zenoh: who follows what, telemetry
on simulated time, the columnar swarm sample, commands and acks, status. Times
are made up; nothing sleeps and no session opens."""

from __future__ import annotations

import dataclasses
import json
import math
import random

import pytest

from gcs_bridge.mavlink import telemetry
from gcs_bridge.zenoh.columns import SWARM_FIELDS, SwarmStateEncoder
from gcs_bridge.zenoh.core import (
    ENCODING_JSON,
    SWARM_STATE_RATE_HZ,
    Ack,
    CommandFor,
    Handled,
    MirrorCore,
    Sample,
    VehicleTelemetry,
)
from gcs_bridge.zenoh.keys import VehicleIdentity
from gcs_bridge.zenoh.payloads import message_payload
from gcs_bridge.zenoh.streams import FOLLOWABLE, STREAMS, zenoh_rates_hz
from vehicle.interface import (
    Arm,
    CommandResult,
    Event,
    FlightMode,
    LandedState,
    Result,
    SetMode,
    Severity,
)

# ---- a core with made-up vehicles -----------------------------------------------------


def vehicle(instance: int, **home) -> VehicleTelemetry:
    identity = VehicleIdentity.of_instance(instance)
    ctx = telemetry.TelemetryContext(sysid=identity.sysid, **home)
    return VehicleTelemetry(identity, telemetry.MessageCache(ctx))


def make_core(*instances: int, worker: str | None = None) -> MirrorCore:
    return MirrorCore([vehicle(i) for i in instances], worker=worker)


def follow(core: MirrorCore, *keys: str, now: float = 0.0) -> None:
    for key in keys:
        core.on_interest(key, True, now)


def run(core: MirrorCore, snapshots, until_s: float) -> list[tuple[float, Sample]]:
    """Drive on_timer at its own deadlines up to ``until_s`` (a bounded loop)."""
    out = []
    for _ in range(100_000):
        t = core.deadline()
        if t is None or t > until_s + 1e-9:
            return out
        out += [(t, s) for s in core.on_timer(t, snapshots(t))]
    raise AssertionError("on_timer did not advance")


def snapshots_at(core: MirrorCore, make_snapshot, **fields):
    return lambda t: {i: make_snapshot(time_s=t, **fields) for i in core.vehicle_ids}


def test_nobody_following_means_nothing_is_built_but_the_schedule_runs(make_snapshot):
    core = make_core(0, 1, 2)
    assert run(core, snapshots_at(core, make_snapshot), 1.0) == []
    slots_per_s = sum(zenoh_rates_hz().values())
    assert core.vehicle_counters(1)["unsubscribed"] == pytest.approx(slots_per_s + len(STREAMS), abs=1)
    assert core.vehicle_counters(1)["published"] == 0


def test_a_lone_vehicle_watches_its_own_keys_exactly(make_snapshot):
    core = make_core(21)
    assert set(core.interest_keys()) == {f"mavquad/22/{name}" for name in FOLLOWABLE}
    assert core.command_selector == "mavquad/22/cmd/*" and core.status_selector == "mavquad/22/status"
    assert core.alive_keys == ("mavquad/22/alive",)
    follow(core, "mavquad/22/heartbeat")
    got = run(core, snapshots_at(core, make_snapshot), 3.0)
    assert [(t, s.key) for t, s in got] == [(k, "mavquad/22/heartbeat") for k in (0.0, 1.0, 2.0, 3.0)]


def test_many_vehicles_watch_a_probe_per_stream_and_one_per_vehicle(make_snapshot):
    core = make_core(0, 1, 2, worker="w0")
    assert core.command_selector == "mavquad/*/cmd/*" and core.status_selector == "mavquad/*/status"
    assert set(core.interest_keys()) == ({f"mavquad/*/{name}" for name in FOLLOWABLE}
                                         | {"mavquad/1/*", "mavquad/2/*", "mavquad/3/*", "mavquad/swarm/w0/state"})
    # someone follows mavquad/*/attitude: every vehicle's attitude, nothing else
    follow(core, "mavquad/*/attitude", "mavquad/1/*", "mavquad/2/*", "mavquad/3/*")
    got = run(core, snapshots_at(core, make_snapshot), 0.1)
    assert {s.key for _, s in got} == {"mavquad/1/attitude", "mavquad/2/attitude", "mavquad/3/attitude"}
    assert len(got) == 3 * 6           # 50 Hz over 0..0.1 s: slots 0, 0.02, ..., 0.1
    # the stream's probe without the vehicle's: not that vehicle
    core.on_interest("mavquad/2/*", False, 0.2)
    assert core.is_followed(1, "attitude") and not core.is_followed(2, "attitude")
    assert not core.is_followed(1, "battery")


def test_a_sample_is_the_mavlink_message_plus_sysid_and_network_at_the_slot_time(make_snapshot):
    core = make_core(254)            # vehicle 255: sysid 1 in network 1
    follow(core, "mavquad/255/attitude", "mavquad/255/global_position_int")
    snap = make_snapshot(time_s=0.52, roll_rad=0.1, pitch_rad=-0.2, yaw_rad=2.0, position_ned_m=(12.5, -3.0, -7.25))
    ctx = telemetry.TelemetryContext(sysid=1)
    for sample in core.on_timer(0.52, {255: snap}):
        assert sample.encoding == ENCODING_JSON == "application/json"
        name = sample.key.rsplit("/", 1)[-1]
        payload = json.loads(sample.payload)
        expected = message_payload(telemetry.ENCODERS[STREAMS[name].message](snap, ctx), 520)
        assert payload == {**expected, "sysid": 1, "network": 1}
        assert payload["time_boot_ms"] == 520


def test_operator_messages_from_before_anyone_followed_are_not_published():
    core = make_core(0, 1)
    follow(core, "mavquad/*/statustext", "mavquad/2/*", now=2.0)
    assert core.event_readers() == (2,)
    events = [Event(1.5, Severity.INFO, "before"), Event(2.0, Severity.WARNING, "as it came"),
              Event(2.5, Severity.CRITICAL, "Motor 1 failed")]
    samples = core.on_events(2, events)
    assert [s.key for s in samples] == ["mavquad/2/statustext"] * 2
    assert [json.loads(s.payload) for s in samples][1] == {
        "severity": 2, "severity_name": "CRITICAL", "text": "Motor 1 failed", "time_boot_ms": 2500,
        "sysid": 2, "network": 0}


# ---- the columnar swarm sample -------------------------------------------------------


def test_one_swarm_sample_per_period_carries_every_vehicle_in_equal_length_arrays(make_snapshot):
    core = make_core(0, 1, 253, 254, worker="w0")
    assert run(core, snapshots_at(core, make_snapshot), 1.0) == []          # only when followed
    assert core.counters["swarm_unsubscribed"] == 11
    follow(core, "mavquad/swarm/w0/state", now=1.0)
    got = run(core, snapshots_at(core, make_snapshot, armed=True, mode=FlightMode.OFFBOARD), 2.0)
    assert len(got) == SWARM_STATE_RATE_HZ                                 # 1.1, 1.2, ..., 2.0
    t, sample = got[-1]
    assert sample.key == "mavquad/swarm/w0/state"
    doc = json.loads(sample.payload)
    assert tuple(doc) == SWARM_FIELDS
    assert {len(v) for v in doc.values()} == {4}
    assert doc["vehicle_id"] == [1, 2, 254, 255]
    assert doc["sysid"] == [1, 2, 254, 1] and doc["network"] == [0, 0, 0, 1]
    assert doc["time_boot_ms"] == [2000] * 4 and doc["armed"] == [True] * 4 and doc["mode"] == ["OFFBOARD"] * 4


def test_swarm_columns_hold_the_numbers_of_global_position_int_and_attitude(make_snapshot):
    rng = random.Random(7)
    homes = [dict(home_lat_deg=rng.uniform(-60, 60), home_lon_deg=rng.uniform(-179, 179),
                  home_alt_m=rng.uniform(-50, 3000)) for _ in range(40)]
    described = [vehicle(i, **home) for i, home in zip(range(250, 290), homes)]
    snaps = []
    for k in range(40):
        pos = (rng.uniform(-5000, 5000), rng.uniform(-5000, 5000), rng.uniform(-300, 0.5))
        vel = (rng.uniform(-30, 30), rng.uniform(-30, 30), rng.uniform(-10, 10))
        if k == 3:
            vel = (400.0, -400.0, 0.0)              # beyond int16 cm/s: clamped as the encoder does
        if k == 4:
            pos = (0.0, 0.0, math.nan)              # a non-finite altitude: 0, as the encoder writes
        snaps.append(make_snapshot(time_s=rng.uniform(0, 1000), position_ned_m=pos, velocity_ned_mps=vel,
                                   roll_rad=rng.uniform(-1, 1), pitch_rad=rng.uniform(-1, 1),
                                   yaw_rad=rng.uniform(-math.pi, math.pi), armed=bool(k % 2),
                                   landed_state=LandedState.IN_AIR))
    doc = json.loads(SwarmStateEncoder([d.identity for d in described],
                                       [d.messages.ctx for d in described]).encode(snaps))
    for k, (d, snap) in enumerate(zip(described, snaps)):
        gpi = message_payload(telemetry.encode_global_position_int(snap, d.messages.ctx), 0)
        att = message_payload(telemetry.encode_attitude(snap, d.messages.ctx), 0)
        row = {name: doc[name][k] for name in SWARM_FIELDS}
        for f in ("lat", "lon", "alt", "relative_alt", "vx", "vy", "vz", "hdg", "time_boot_ms"):
            assert row[f] == gpi[f] and type(row[f]) is int, (k, f)
        for f in ("roll", "pitch", "yaw"):
            assert row[f] == att[f], (k, f)
        assert (row["vehicle_id"], row["sysid"], row["network"]) == dataclasses.astuple(d.identity)
        assert row["armed"] is snap.armed and row["landed_state"] == "IN_AIR" and row["mode"] == "HOLD"


def test_the_swarm_encoder_refuses_mismatched_inputs():
    with pytest.raises(ValueError, match="one entry per vehicle"):
        SwarmStateEncoder([VehicleIdentity.of_instance(0)], [])
    with pytest.raises(ValueError, match="snapshots"):
        SwarmStateEncoder([VehicleIdentity.of_instance(0)], [telemetry.TelemetryContext()]).encode([])


# ---- commands ---------------------------------------------------------------------------


def test_a_command_for_our_vehicle_is_handed_out_then_answered():
    core = make_core(0, 254)
    handled = core.handle("mavquad/255/cmd/arm", b'{"arm": true, "id": "a1"}', 3.5)
    assert handled == Handled(command=CommandFor(255, "arm", Arm(), "a1"))
    ack = core.answer(handled.command, CommandResult(Result.ACCEPTED), 3.5)
    assert (ack.key, ack.reply_key, ack.accepted) == ("mavquad/255/cmd/ack", "mavquad/255/cmd/arm", True)
    assert json.loads(ack.payload) == {"command": "arm", "accepted": True, "result": "ACCEPTED", "reason": "",
                                       "time_boot_ms": 3500, "sysid": 1, "network": 1, "id": "a1"}
    assert ack.sample == Sample("mavquad/255/cmd/ack", ack.payload) and ack.reply.key == "mavquad/255/cmd/arm"
    denied = core.answer(core.handle("mavquad/1/cmd/mode", b'{"mode": "offboard"}', 4.0).command,
                         CommandResult(Result.TEMPORARILY_REJECTED, "Offboard denied"), 4.0)
    assert denied.result is Result.TEMPORARILY_REJECTED and not denied.accepted
    assert core.vehicle_counters(255)["commands_accepted"] == 1 and core.vehicle_counters(1)["commands_denied"] == 1


def test_a_malformed_or_unknown_command_is_refused_with_a_final_ack():
    core = make_core(0, 1)
    nan = core.handle("mavquad/2/cmd/velocity", b'{"vx": NaN, "id": 7}', 1.0)
    assert nan.command is None and nan.ack.result is Result.DENIED and nan.ack.request_id == 7
    assert "NaN is not a finite number" in nan.ack.reason
    unknown = core.handle("mavquad/2/cmd/selfdestruct", b"{}", 1.0).ack
    assert unknown.result is Result.UNSUPPORTED and unknown.reply_key == "mavquad/2/cmd/selfdestruct"
    assert core.vehicle_counters(2)["commands"] == 2 and core.vehicle_counters(2)["commands_malformed"] == 2


@pytest.mark.parametrize("key", ["mavquad/7/cmd/arm", "mavquad/1/cmd/ack", "mavquad/01/cmd/arm",
                                 "mavquad/x/cmd/arm", "other/1/cmd/arm", "mavquad/1/arm", "mavquad/1/cmd/a/b"])
def test_keys_that_are_not_ours_are_ignored_without_an_ack(key):
    core = make_core(0, 1)
    assert core.handle(key, b'{"arm": true}', 0.0).ignored
    assert core.vehicle_counters(1)["commands"] == 0


def test_wildcard_command_keys_reach_the_vehicles_they_name():
    core = make_core(0, 1, 11)
    assert core.command_keys("mavquad/*/cmd/mode") == ("mavquad/1/cmd/mode", "mavquad/2/cmd/mode",
                                                       "mavquad/12/cmd/mode")
    assert core.command_keys("mavquad/1$*/cmd/land") == ("mavquad/1/cmd/land", "mavquad/12/cmd/land")
    assert core.command_keys("mavquad/2/cmd/land") == ("mavquad/2/cmd/land",)
    assert core.command_keys("mavquad/**") == () and core.command_keys("mavquad/*/cmd/ack") == ()
    assert core.handle("mavquad/12/cmd/mode", b'{"mode": "POSCTL"}', 0.0).command.command == SetMode(FlightMode.POSCTL)


def test_items_are_frozen_and_a_handled_cannot_be_both():
    core = make_core(0)
    ack = core.handle("mavquad/1/cmd/land", b"[]", 0.0).ack
    assert isinstance(ack, Ack)
    with pytest.raises(dataclasses.FrozenInstanceError):
        ack.reason = "fine"
    with pytest.raises(ValueError, match="one or the other"):
        Handled(command=CommandFor(1, "land", Arm()), ack=ack)


# ---- status ------------------------------------------------------------------------------


def test_status_targets_and_the_reply_carry_identity_and_counters(make_snapshot):
    core = make_core(0, 254)
    assert core.status_targets("mavquad/255/status") == (255,)
    assert core.status_targets("mavquad/*/status") == (1, 255) == core.status_targets("mavquad/**")
    assert core.status_targets("mavquad/2/status") == () and core.status_targets("mavquad/255/alive") == ()
    reply = core.status(255, make_snapshot(time_s=1.25), {"publish_errors": 0, "commands_dropped": 3})
    assert reply.key == "mavquad/255/status"
    doc = json.loads(reply.payload)
    assert (doc["vehicle_id"], doc["sysid"], doc["network"], doc["time_boot_ms"]) == (255, 1, 1, 1250)
    zc = doc["counters"]["zenoh"]
    assert zc["status_queries"] == 1 and zc["commands_dropped"] == 3 and zc["commands_foreign"] == 0


# ---- misuse is ours: raise ---------------------------------------------------------------


def test_misuse_raises():
    with pytest.raises(ValueError, match="at least one"):
        MirrorCore([])
    with pytest.raises(ValueError, match="unique"):
        MirrorCore([vehicle(0), vehicle(0)])
    with pytest.raises(ValueError, match="interest keys"):
        make_core(0).on_interest("mavquad/*/attitude", True, 0.0)
