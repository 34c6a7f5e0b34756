#!/usr/bin/env python3
"""Fly a mavquad vehicle over zenoh: arm, take off, fly north in OFFBOARD, land.

    python tools/zenoh_fly.py                        # vehicle 0 (sysid 1), its peer on tcp/127.0.0.1:7447
    python tools/zenoh_fly.py --router --sysid 2     # through `mavquad router`

Needs only eclipse-zenoh. Commands are zenoh queries (``get`` with a JSON
payload), so each one returns its ack; the velocity setpoints are plain puts,
one per LOCAL_POSITION_NED sample, so they keep the > 2 Hz (simulated time)
that OFFBOARD wants however fast the vehicle runs. Every wait is bounded by
--timeout seconds of wall time. Exit code 0 when the vehicle flew north and
landed.
"""

from __future__ import annotations

import argparse
import json
import queue
import sys
import time

import zenoh

PEER_BASE_PORT = 7447
ROUTER_ENDPOINT = "tcp/127.0.0.1:7446"
SETPOINTS_BEFORE_OFFBOARD = 5     # PX4 wants setpoints flowing before the switch
ACK_TIMEOUT_S = 3.0


class FlightError(RuntimeError):
    pass


class ZenohVehicle:
    """The few calls this example needs, over one session."""

    def __init__(self, session: zenoh.Session, prefix: str, sysid: int) -> None:
        self.session = session
        self.base = f"{prefix}/{sysid}"
        self.samples: queue.SimpleQueue = queue.SimpleQueue()
        self.latest: dict[str, dict] = {}
        self._subs = [
            session.declare_subscriber(f"{self.base}/{topic}", self._enqueue)
            for topic in ("heartbeat", "local_position_ned")
        ]

    def _enqueue(self, sample: zenoh.Sample) -> None:      # zenoh thread: enqueue only
        self.samples.put((str(sample.key_expr).rsplit("/", 1)[-1], sample.payload.to_bytes()))

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()

    def command(self, name: str, body: dict) -> dict:
        """Send one command as a query and return its ack (FlightError if refused)."""
        replies = self.session.get(f"{self.base}/cmd/{name}", payload=json.dumps(body),
                                   timeout=ACK_TIMEOUT_S)
        for reply in replies:
            if reply.ok is None:
                raise FlightError(f"{name}: error reply {reply.err.payload.to_string()}")
            ack = json.loads(reply.ok.payload.to_bytes())
            print(f"  {name} {json.dumps(body)} -> {ack['result']} {ack['reason']}".rstrip(), flush=True)
            if not ack["accepted"]:
                raise FlightError(f"{name} refused: {ack['reason']}")
            return ack
        raise FlightError(f"{name}: no reply within {ACK_TIMEOUT_S} s (is the vehicle on {self.base}?)")

    def setpoint(self, body: dict) -> None:
        self.session.put(f"{self.base}/cmd/velocity", json.dumps(body))

    def next_sample(self, deadline: float) -> tuple[str, dict]:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            raise FlightError("timed out waiting for telemetry")
        try:
            topic, data = self.samples.get(timeout=remaining)
        except queue.Empty:
            raise FlightError("timed out waiting for telemetry") from None
        payload = json.loads(data)
        self.latest[topic] = payload
        return topic, payload

    def wait_for(self, what: str, done, deadline: float, on_position=None) -> dict:
        """Consume telemetry until done(latest) is true; on_position runs per position sample."""
        while True:
            topic, _ = self.next_sample(deadline)
            if topic == "local_position_ned" and on_position is not None:
                on_position(self.latest["local_position_ned"])
            if done(self.latest):
                return self.latest
            if time.monotonic() > deadline:
                raise FlightError(f"timed out: {what}")


def fly(vehicle: ZenohVehicle, altitude_m: float, speed_mps: float, seconds: float, deadline: float) -> float:
    print("waiting for the vehicle", flush=True)
    vehicle.wait_for("first telemetry", lambda s: "heartbeat" in s and "local_position_ned" in s, deadline)
    vehicle.command("arm", {"arm": True})
    vehicle.command("takeoff", {"altitude": altitude_m})
    vehicle.wait_for("takeoff altitude", lambda s: -s["local_position_ned"]["z"] > altitude_m - 0.3, deadline)
    print(f"at {altitude_m:.1f} m; streaming vx = {speed_mps} m/s north", flush=True)

    north = {"vx": speed_mps, "vy": 0.0, "vz": 0.0}
    sent = {"n": 0}

    def stream(_pos: dict) -> None:
        vehicle.setpoint(north)
        sent["n"] += 1

    vehicle.wait_for("setpoints flowing", lambda s: sent["n"] >= SETPOINTS_BEFORE_OFFBOARD, deadline, stream)
    vehicle.command("mode", {"mode": "OFFBOARD"})
    start = vehicle.latest["local_position_ned"]
    t_end_ms = start["time_boot_ms"] + seconds * 1000.0
    end = vehicle.wait_for("north leg", lambda s: s["local_position_ned"]["time_boot_ms"] >= t_end_ms, deadline, stream)
    moved = end["local_position_ned"]["x"] - start["x"]
    print(f"flew {moved:.2f} m north in {seconds:.1f} s (simulated)", flush=True)

    vehicle.command("land", {})
    vehicle.wait_for("landing", lambda s: s.get("heartbeat", {}).get("landed_state") == "ON_GROUND"
                     and -s["local_position_ned"]["z"] < 0.2, deadline)
    print("landed", flush=True)
    return moved


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sysid", type=int, default=1)
    ap.add_argument("--prefix", default="mavquad")
    ap.add_argument("--connect", action="append", metavar="EP", help="endpoint (default: the vehicle's own peer)")
    ap.add_argument("--router", action="store_true", help=f"connect as a client of `mavquad router` ({ROUTER_ENDPOINT})")
    ap.add_argument("--altitude", type=float, default=3.0, help="takeoff altitude, m")
    ap.add_argument("--speed", type=float, default=2.0, help="northward speed, m/s")
    ap.add_argument("--seconds", type=float, default=4.0, help="length of the north leg, simulated s")
    ap.add_argument("--timeout", type=float, default=120.0, help="give up after this many wall seconds")
    args = ap.parse_args(argv)

    mode = "client" if args.router else "peer"
    connect = [ROUTER_ENDPOINT] if args.router else (args.connect or [f"tcp/127.0.0.1:{PEER_BASE_PORT + args.sysid - 1}"])
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("connect/endpoints", json.dumps(connect))
    deadline = time.monotonic() + args.timeout
    with zenoh.open(conf) as session:
        vehicle = ZenohVehicle(session, args.prefix, args.sysid)
        try:
            moved = fly(vehicle, args.altitude, args.speed, args.seconds, deadline)
        except FlightError as exc:
            print(f"zenoh_fly: {exc}", file=sys.stderr, flush=True)
            return 1
        finally:
            vehicle.close()
    return 0 if moved > 0.5 * args.speed * args.seconds * 0.5 else 1


if __name__ == "__main__":
    sys.exit(main())
