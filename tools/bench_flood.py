"""A hostile flood at a real vehicle's API port beside a well-behaved client: does the loop keep real time?

Three processes, all real: ``mavquad run`` (the vehicle, at 1x), one or more
flooders (this script with ``--as-flooder``) and the legitimate client (this
process). The flooders send, from one socket each, a mix of four kinds of
hostile datagrams at --rate datagrams/s for --seconds (or --datagrams in all):

  random     random bytes of random length
  mutated    a valid frame of a random message with a few bytes flipped
  truncated  a valid frame cut short
  valid      a random message's random payload with a correct CRC, addressed
             to the vehicle or broadcast: the costly kind, it must be decoded

The client streams SET_POSITION_TARGET_LOCAL_NED at 50 Hz, each followed by a
TIMESYNC whose answer gives the round trip through the same input path (an
upper bound on how long a setpoint waits before it is applied; a TIMESYNC
answered means the setpoint before it was handled too, as one peer's frames
are served in order), and counts the ATTITUDE it receives (the API link
streams it at 50 Hz).

Printed (measured on whatever else the machine is doing; say so when quoting):
the vehicle's real-time factor and stalls from its own summary line, ATTITUDE
rate against nominal, the share of the client's setpoints answered, the
round-trip median / 90th percentile and the share within one control period,
the vehicle's CPU during the flood, the flooders' achieved rate and CPU, the
vehicle's drops by reason (the summary line's counters) and its RSS before and
after the flood.

    python tools/bench_flood.py                                # 50 000/s for 10 s
    python tools/bench_flood.py --rate 300000 --flooders 2     # does the loop keep real time?
    python tools/bench_flood.py --datagrams 1000000            # a million, as fast as they go
    python tools/bench_flood.py --rounds 3                     # medians of three runs

It binds the instance's ports (--instance, default 35) and 14540+N; run it
where nothing else uses them.
"""

from __future__ import annotations

import argparse
import json
import random
import re
import select
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from pymavlink.dialects.v20 import common as M  # noqa: E402

from gcs_bridge.cli.bench_runtime import _cpu_of, start_vehicle, stop_process  # noqa: E402
from gcs_bridge.mavlink.framing import Framer  # noqa: E402
from gcs_bridge.mavlink.layout import addressing  # noqa: E402
from gcs_bridge.mavlink.routing import TARGET_SYSTEM_OFFSET  # noqa: E402

KINDS = ("random", "mutated", "truncated", "valid")
POOL = 8192                  # distinct hostile datagrams each flooder cycles through
SETPOINT_PERIOD_S = 0.02     # the client's stream: 50 Hz
ATTITUDE_NOMINAL_HZ = 50.0   # telemetry.ONBOARD_RATES_HZ on the API link
CONTROL_PERIOD_S = 0.004     # the vehicle's control period (250 Hz)
WARMUP_S = 2.0               # before the flood: the client is heard, streams run


# ---- the flooder ----------------------------------------------------------------


def hostile_pool(seed: int, sysid: int, size: int = POOL) -> list[bytes]:
    """``size`` hostile datagrams, the four KINDS in turn."""
    rng = random.Random(seed)
    classes = sorted(M.mavlink_map.values(), key=lambda c: c.id)
    framer = Framer(200, 1)

    def valid_frame() -> bytes:
        cls = rng.choice(classes)
        payload = bytearray(rng.randbytes(cls.unpacker.size))
        ofs = TARGET_SYSTEM_OFFSET.get(cls.id)
        if ofs is not None:
            payload[ofs] = rng.choice((0, sysid))
        return framer.frame_payload(cls.id, bytes([cls.crc_extra]), bytes(payload))

    pool = []
    for i in range(size):
        kind = KINDS[i % len(KINDS)]
        if kind == "random":
            pool.append(rng.randbytes(rng.randrange(1, 300)))
        elif kind == "mutated":
            b = bytearray(valid_frame())
            for _ in range(rng.randrange(1, 4)):
                b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
            pool.append(bytes(b))
        elif kind == "truncated":
            f = valid_frame()
            pool.append(f[: rng.randrange(1, len(f))])
        else:
            pool.append(valid_frame())
    return pool


def flooder(port: int, rate: float, seconds: float, count: int, seed: int, sysid: int) -> dict:
    """Send at ``rate`` per second (0: as fast as possible) until ``seconds`` or
    ``count`` datagrams, whichever comes first; pace in 1 ms slices."""
    pool = hostile_pool(seed, sysid)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
    dest = ("127.0.0.1", port)
    sendto = sock.sendto
    sent = errors = 0
    t0 = time.perf_counter()
    cpu0 = time.process_time()
    end = t0 + seconds
    i = 0
    while sent + errors < count:
        now = time.perf_counter()
        if now >= end:
            break
        due = count if rate <= 0 else min(count, int((now - t0) * rate) + 1)
        while sent + errors < due:
            try:
                sendto(pool[i], dest)
                sent += 1
            except OSError:          # a full send buffer: the datagram is lost here, not at the vehicle
                errors += 1
            i = (i + 1) % len(pool)
        if rate > 0:
            time.sleep(0.001)
    wall = time.perf_counter() - t0
    sock.close()
    return {"sent": sent, "send_errors": errors, "wall_s": wall, "cpu_s": time.process_time() - cpu0}


# ---- the client and the vehicle -----------------------------------------------


def _setpoint(mav: M.MAVLink, sysid: int) -> bytes:
    mask = 0b0000_1111_1100_0111               # velocity only
    return M.MAVLink_set_position_target_local_ned_message(
        0, sysid, 1, M.MAV_FRAME_LOCAL_NED, mask, 0, 0, 0, 0.0, 0, 0, 0, 0, 0, 0, 0).pack(mav)


def _rss_kb(pid: int) -> int:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    return -1


SUMMARY = re.compile(r"real-time factor ([\d.]+), cpu (\d+)%, stalls (\d+)\); (.*)")


def parse_summary(text: str) -> dict:
    """The vehicle's closing line: real-time factor, stalls and its key=value counters."""
    for line in text.splitlines():
        m = SUMMARY.search(line)
        if m:
            counters = dict((k, int(v)) for k, v in re.findall(r"(\w+)=(\d+)", m.group(4)))
            return {"rtf": float(m.group(1)), "cpu_percent": int(m.group(2)), "stalls": int(m.group(3)),
                    "counters": counters}
    return {}


def one_round(args, seed: int) -> dict:
    a = addressing(args.instance)
    flood_s = args.seconds if args.datagrams is None else args.max_seconds
    count = 2**62 if args.datagrams is None else args.datagrams
    cmd = [sys.executable, "-m", "gcs_bridge.cli", "run", "--instance", str(args.instance), "--no-zenoh",
           "--duration", f"{WARMUP_S + flood_s + 1.0 + 600:g}"]
    vehicle = start_vehicle(cmd, cwd=str(REPO))
    client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    client.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    client.bind(("127.0.0.1", 0))
    client.setblocking(False)
    mav = M.MAVLink(None, 245, 190)
    parser = M.MAVLink(None, 0, 0)
    parser.robust_parsing = True
    dest = ("127.0.0.1", a.api_bind)
    rtts: list[float] = []
    attitude = 0
    sent_setpoints = 0          # during the flood
    sent_in_all = 0             # over the whole run, against the vehicle's count of applied ones
    flooders: list[subprocess.Popen] = []
    try:
        t0 = time.monotonic()
        next_sp = t0
        flood_at = t0 + WARMUP_S
        flood_end = None
        rss_before = rss_after = -1
        cpu_before = cpu_after = 0.0
        flood_wall = 0.0
        while True:
            now = time.monotonic()
            if flooders == [] and now >= flood_at:
                rss_before, cpu_before = _rss_kb(vehicle.pid), _cpu_of(vehicle.pid)
                per = args.rate / args.flooders
                flooders = [subprocess.Popen(
                    [sys.executable, __file__, "--as-flooder", str(a.api_bind), str(per), str(flood_s),
                     str(count // args.flooders), str(seed * 100 + k), str(a.sysid)],
                    stdout=subprocess.PIPE, text=True) for k in range(args.flooders)]
                flood_started = time.monotonic()
            if flooders and flood_end is None and all(f.poll() is not None for f in flooders):
                flood_end = time.monotonic()
                flood_wall = flood_end - flood_started
                rss_after, cpu_after = _rss_kb(vehicle.pid), _cpu_of(vehicle.pid)
            if flood_end is not None and now > flood_end + 0.5:
                break
            if now - t0 > WARMUP_S + flood_s + 60:
                break                                            # bounded whatever happens
            if now >= next_sp:
                stamp = time.monotonic_ns()
                client.sendto(_setpoint(mav, a.sysid), dest)
                client.sendto(M.MAVLink_timesync_message(0, stamp).pack(mav), dest)
                sent_in_all += 1
                if flooders and flood_end is None:
                    sent_setpoints += 1
                next_sp += SETPOINT_PERIOD_S
            ready, _, _ = select.select([client], [], [], max(0.0, min(next_sp - time.monotonic(), 0.005)))
            if not ready:
                continue
            for _ in range(256):
                try:
                    data = client.recv(65535)
                except BlockingIOError:
                    break
                for msg in parser.parse_buffer(data) or []:
                    kind = msg.get_type()
                    in_flood = flooders and flood_end is None
                    if kind == "ATTITUDE" and in_flood:
                        attitude += 1
                    elif kind == "TIMESYNC" and msg.tc1 != 0 and in_flood:
                        rtts.append((time.monotonic_ns() - msg.ts1) / 1e9)
        reports = [json.loads(f.communicate(timeout=30)[0] or "{}") for f in flooders]
    finally:
        for f in flooders:
            if f.poll() is None:
                f.kill()
                f.wait()
        client.close()
        stop_process(vehicle)
    summary = parse_summary(vehicle.stdout.read() if vehicle.stdout else "")
    vehicle.stdout.close()
    sent = sum(r.get("sent", 0) for r in reports)
    c = summary.get("counters", {})
    return {
        "flood_wall_s": flood_wall, "flood_sent": sent,
        "flood_rate": sent / flood_wall if flood_wall else 0.0,
        "flooder_cpu_percent": 100.0 * sum(r.get("cpu_s", 0.0) for r in reports) / flood_wall if flood_wall else 0.0,
        "rtf": summary.get("rtf", float("nan")), "stalls": summary.get("stalls", -1),
        "attitude_hz": attitude / flood_wall if flood_wall else 0.0,
        "setpoints_sent": sent_setpoints, "setpoints_sent_in_all": sent_in_all,
        "setpoints_applied": c.get("setpoints", -1),
        "rtt_median_ms": 1e3 * statistics.median(rtts) if rtts else float("nan"),
        "rtt_p90_ms": 1e3 * statistics.quantiles(rtts, n=10)[-1] if len(rtts) >= 10 else float("nan"),
        "within_period_percent": 100.0 * sum(r <= CONTROL_PERIOD_S for r in rtts) / max(1, sent_setpoints),
        "answered_percent": 100.0 * len(rtts) / max(1, sent_setpoints),
        "vehicle_cpu_percent": 100.0 * (cpu_after - cpu_before) / flood_wall if flood_wall else 0.0,
        "rss_before_mb": rss_before / 1024, "rss_after_mb": rss_after / 1024,
        "drops": {k: c.get(k, 0) for k in ("bad_magic", "bad_length", "bad_crc", "unknown", "foreign", "shed",
                                           "kernel_drops", "sig_rejected")},
        "handled": c.get("in", 0),
    }


def main() -> int:
    if len(sys.argv) > 1 and sys.argv[1] == "--as-flooder":
        port, rate, seconds, count, seed, sysid = sys.argv[2:8]
        print(json.dumps(flooder(int(port), float(rate), float(seconds), int(count), int(seed), int(sysid))))
        return 0
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rate", type=float, default=50_000.0, help="hostile datagrams per second, all flooders (0: flat out)")
    ap.add_argument("--seconds", type=float, default=10.0, help="length of the flood (wall)")
    ap.add_argument("--datagrams", type=int, default=None,
                    help="send this many in all instead (at --rate, or flat out with --rate 0)")
    ap.add_argument("--max-seconds", type=float, default=120.0, help="bound on a --datagrams run")
    ap.add_argument("--flooders", type=int, default=1, help="flooder processes (each its own socket)")
    ap.add_argument("--rounds", type=int, default=1, help="runs; the table shows their medians")
    ap.add_argument("--instance", type=int, default=35, help="the vehicle's instance (its ports)")
    args = ap.parse_args()
    if args.datagrams is not None and args.rate == 50_000.0 and "--rate" not in sys.argv:
        args.rate = 0.0
    results = [one_round(args, seed) for seed in range(args.rounds)]

    def med(key: str) -> float:
        return statistics.median(r[key] for r in results)

    print(f"flood: {med('flood_sent'):.0f} datagrams in {med('flood_wall_s'):.1f} s = {med('flood_rate'):.0f}/s "
          f"from {args.flooders} flooder(s) using {med('flooder_cpu_percent'):.0f}% of a core "
          f"(median of {len(results)} round(s))")
    print(f"real-time factor {med('rtf'):.3f}, stalls {med('stalls'):.0f}, vehicle CPU {med('vehicle_cpu_percent'):.0f}% "
          f"of a core during the flood")
    print(f"ATTITUDE {med('attitude_hz'):.1f} Hz of {ATTITUDE_NOMINAL_HZ:.0f} ({100 * med('attitude_hz') / ATTITUDE_NOMINAL_HZ:.0f}%)")
    print(f"client: {med('setpoints_sent'):.0f} setpoints sent during the flood, {med('answered_percent'):.0f}% "
          f"answered (their TIMESYNC), round trip median {med('rtt_median_ms'):.2f} ms, p90 "
          f"{med('rtt_p90_ms'):.2f} ms, {med('within_period_percent'):.0f}% within one control period "
          f"({CONTROL_PERIOD_S * 1e3:.0f} ms); the vehicle accepted {med('setpoints_applied'):.0f} setpoints in the "
          f"run (the flood's valid ones too) of the client's {med('setpoints_sent_in_all'):.0f}")
    drops = results[len(results) // 2]["drops"]
    print("drops by reason: " + " ".join(f"{k}={v}" for k, v in drops.items())
          + f"; frames handled {results[len(results) // 2]['handled']}")
    print(f"vehicle RSS {med('rss_before_mb'):.1f} MB before the flood, {med('rss_after_mb'):.1f} MB after")
    return 0


if __name__ == "__main__":
    sys.exit(main())
