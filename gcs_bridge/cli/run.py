"""`mavquad run`: the vehicle on its real-time loop, with its MAVLink links (and zenoh).

Prints the connection strings at start, ends with a line that starts with
``mavquad ready:`` (what test harnesses wait for), stops cleanly on SIGINT or
SIGTERM (exit status 0) and prints a one-line summary at exit.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import signal
import sys
from pathlib import Path


READY_PREFIX = "mavquad ready:"


def _speed(text: str) -> float | None:
    if text.strip().lower() in ("max", "inf", "fast"):
        return None
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"speed must be a number or 'max', got {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"speed must be positive, got {text!r}")
    return value


def _home(text: str) -> tuple[float, float, float]:
    parts = text.split(",")
    try:
        lat, lon, alt = (float(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"home must be LAT,LON,ALT (degrees, degrees, metres AMSL), got {text!r}") from None
    if not (-90 <= lat <= 90 and -180 <= lon <= 180 and math.isfinite(alt)):
        raise argparse.ArgumentTypeError(f"home {text!r} is not a latitude, longitude and altitude")
    return lat, lon, alt


def _param(text: str) -> tuple[str, float]:
    name, sep, value = text.partition("=")
    if not sep or not name:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE, got {text!r}")
    try:
        return name.strip(), float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{name}: value must be a number, got {value!r}") from None


def _positive(text: str) -> float:
    value = float(text)
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be positive, got {text!r}")
    return value


def _udp_out(text: str):
    from gcs_bridge.mavlink.link import parse_udp_url

    try:
        return parse_udp_url(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _rate_cap(text: str) -> float:
    from gcs_bridge.mavlink.telemetry import MAX_RATE_HZ

    value = _positive(text)
    if value > MAX_RATE_HZ:
        raise argparse.ArgumentTypeError(f"must be at most {MAX_RATE_HZ:g} Hz, got {text!r}")
    return value


def add_parser(sub: argparse._SubParsersAction) -> None:
    from gcs_bridge.mavlink.layout import MAX_INSTANCES
    from gcs_bridge.mavlink.telemetry import DEFAULT_HOME
    from gcs_bridge.zenoh.session import add_zenoh_arguments

    p = sub.add_parser("run", help="fly the virtual quadrotor: MAVLink on UDP (PX4 SITL ports), zenoh mirror")
    p.add_argument("--instance", type=int, default=0, metavar="N",
                   help=f"vehicle N (0..{MAX_INSTANCES - 1}) of a swarm: for N < 40 PX4 SITL's ports 18570+N / "
                        "14580+N, API destination 14540+N; beyond, the swarm layout (README); sysid 1 + N %% 254 "
                        "(default 0)")
    p.add_argument("--sysid", type=int, default=None, help="MAVLink system id (default: the layout's, 1 + instance %% 254)")
    p.add_argument("--rate-cap", type=_rate_cap, default=None, metavar="HZ",
                   help="no MAVLink stream of any link faster than HZ, requested rates included (default: no cap)")
    p.add_argument("--speed", type=_speed, default=1.0, metavar="K|max",
                   help="simulated seconds per wall second, or 'max' for as fast as possible (default 1)")
    p.add_argument("--duration", type=_positive, default=None, metavar="S", help="stop after S simulated seconds")
    p.add_argument("--home", type=_home, default=DEFAULT_HOME, metavar="LAT,LON,ALT",
                   help="home position, degrees and metres AMSL (default PX4 SITL's %s)" % ",".join(map(str, DEFAULT_HOME)))
    p.add_argument("--out", type=_udp_out, action="append", default=[], metavar="udp:HOST:PORT",
                   help="another MAVLink destination (repeatable); GCS stream rates")
    p.add_argument("--log", default=None, metavar="FILE.tlog", help="record every MAVLink frame sent and received")
    p.add_argument("--bind", default="127.0.0.1", metavar="ADDR", help="address to bind the links to (default 127.0.0.1)")
    p.add_argument("--param", type=_param, action="append", default=[], metavar="NAME=VALUE",
                   help="set a parameter for this run (repeatable); overrides --params-file and is not saved to it")
    p.add_argument("--params-file", default=None, metavar="FILE.params",
                   help="keep the parameters in FILE (QGroundControl's .params format): loaded at start, created "
                        "from the defaults if missing, saved after every accepted PARAM_SET and on "
                        "MAV_CMD_PREFLIGHT_STORAGE")
    p.add_argument("--airframe", default=None, metavar="FILE", help="airframe TOML file (default: the paper's Table 1)")
    p.add_argument("--signing-key", default=None, metavar="FILE",
                   help="MAVLink 2 signing key: FILE holds 64 hexadecimal characters (signing on), or does not exist "
                        "yet (signing off until a SETUP_SIGNING, whose key is stored there, mode 0600); the "
                        "timestamp is kept in FILE.timestamp. Zenoh commands are refused while signing is on")
    p.add_argument("--seed", type=int, default=0, help="random seed (wind gusts)")
    add_zenoh_arguments(p)
    p.set_defaults(func=run_command)


def _banner(args, sysid: int, plans, speed: float | None, where) -> list[str]:
    """``where``: the instance's VehicleAddressing."""
    n = args.instance
    lat, lon, alt = args.home
    lines = [
        f"mavquad run: sysid {sysid}, instance {n}, speed {'max' if speed is None else f'{speed:g}x'}, "
        f"home {lat:.7f},{lon:.7f},{alt:.1f}",
    ]
    for plan in plans:
        dest = "-" if plan.destination is None else f"{plan.destination[0]}:{plan.destination[1]}"
        lines.append(f"  {plan.name:<4} link {plan.bind[0]}:{plan.bind[1]} -> {dest}")
    api_dest, gcs_dest = where.api_dest, where.gcs_dest
    qgc = (f"nothing to type, it listens on UDP {gcs_dest}" if where.network == 0
           else f"add a UDP comm link listening on port {gcs_dest} (MAVLink network {where.network})")
    lines += [
        "connect with:",
        f"  QGroundControl: {qgc}",
        f"  MAVProxy:       mavproxy.py --master=udpin:127.0.0.1:{gcs_dest}",
        f"  MAVSDK:         udpin://127.0.0.1:{api_dest}  (mavsdk 4: Mavsdk(cfg).add_any_connection(...);"
        f" mavsdk<4: System().connect(system_address=...))",
        f"  pymavlink:      mavutil.mavlink_connection(\"udpin:127.0.0.1:{api_dest}\")",
        f"  or send to the vehicle's own port: mavutil.mavlink_connection(\"udpout:127.0.0.1:{where.api_bind}\")",
    ]
    lines.append(
        f"{READY_PREFIX} sysid={sysid} gcs={where.gcs_bind} api={where.api_bind} api_dest={api_dest}"
    )
    return lines


def run_command(args: argparse.Namespace) -> int:
    from gcs_bridge.mavlink.layout import LayoutError, addressing
    from gcs_bridge.mavlink.link import MavlinkBridge, default_link_plans
    from gcs_bridge.mavlink.signing import Signing
    from gcs_bridge.mavlink.signing_store import KeyStore, SigningKeyError
    from gcs_bridge.mavlink.telemetry import MessageCache, TelemetryContext
    from gcs_bridge.mavlink.tlog import TlogWriter
    from gcs_bridge.zenoh.mirror import make_zenoh_port
    from gcs_bridge.zenoh.signing_gate import SignedOnlyCommands
    from vehicle.airframe import DEFAULT_AIRFRAME, AirframeError, load_airframe
    from vehicle.params import ParameterError, ParameterStore
    from vehicle.params_file import ParamsFile, ParamsFileError, open_store
    from vehicle.params_saver import ParamsSaver
    from vehicle.runtime import Runtime
    from vehicle.sim import Vehicle

    def fail(text: str) -> int:
        print(f"mavquad run: {text}", file=sys.stderr)
        return 2

    try:
        where = addressing(args.instance)
    except LayoutError as exc:
        return fail(f"--instance: {exc}")
    sysid = where.sysid if args.sysid is None else args.sysid
    if not 1 <= sysid <= 255:
        return fail(f"--sysid must be 1..255, got {sysid}")
    try:
        airframe = DEFAULT_AIRFRAME if args.airframe is None else load_airframe(args.airframe)
    except AirframeError as exc:
        return fail(str(exc))
    params_file = None if args.params_file is None else ParamsFile(Path(args.params_file), sysid)
    try:   # before anything is bound: a bad file is refused with its line, exit status 2
        if params_file is None:
            params = ParameterStore(dict(args.param))
        else:
            params, contents = open_store(params_file, dict(args.param))
            for note in contents.skipped:
                print(f"mavquad run: --params-file {params_file.path}: skipped {note}", file=sys.stderr)
    except ParamsFileError as exc:
        return fail(f"--params-file {exc}")
    except ParameterError as exc:
        return fail(f"--param {exc}")

    try:   # a malformed key file is refused before anything is bound
        signing = Signing() if args.signing_key is None else Signing.from_store(KeyStore(Path(args.signing_key)))
    except SigningKeyError as exc:
        return fail(f"--signing-key {exc}")

    vehicle = Vehicle(airframe, params, seed=args.seed)
    saver = None
    if params_file is not None:
        saver = ParamsSaver()
        saver.attach(params, params_file, written=True)
    lat, lon, alt = args.home
    ctx = TelemetryContext(sysid=sysid, instance=args.instance, home_lat_deg=lat, home_lon_deg=lon, home_alt_m=alt)
    messages = MessageCache(ctx)   # one encode per message and instant, for the bridge and the mirror
    plans = default_link_plans(args.instance, bind_host=args.bind, outs=tuple(args.out))
    tlog = None
    if args.log:
        try:
            tlog = TlogWriter(args.log)
        except OSError as exc:
            return fail(f"--log {args.log}: {exc.strerror}")
    try:
        bridge = MavlinkBridge.open(vehicle, ctx, plans, tlog=tlog, messages=messages, rate_cap_hz=args.rate_cap,
                                    signing=signing)
    except OSError as exc:
        if tlog is not None:
            tlog.close()
        if saver is not None:
            saver.close()
        return fail(f"cannot bind the MAVLink ports ({exc.strerror}); is instance {args.instance} already running?")
    # The bridge goes first: the runtime lets only the first port wait on input
    # (the bridge's sockets), and runs timers in this order, so the zenoh mirror
    # encodes right after the bridge, on warm caches.
    ports = [bridge]
    # zenoh keys carry the vehicle id (1 + instance: unique where sysids repeat),
    # or the sysid given with --sysid
    # (zenoh commands carry no signature: refused whenever signing is on)
    zenoh_port = make_zenoh_port(args, SignedOnlyCommands(vehicle, signing),
                                 sysid if args.sysid is not None else where.vehicle_id, messages)
    if zenoh_port is not None:
        ports.append(zenoh_port)

    # show the real bound ports (--out links bind an ephemeral one)
    plans = [dataclasses.replace(p, bind=bridge.links[p.name].bound) for p in plans]
    runtime = Runtime(vehicle, ports, speed=args.speed, duration_s=args.duration,
                      on_stall=lambda *stall: print(f"mavquad: {describe_stall(*stall)}", file=sys.stderr, flush=True))

    def stop(signum, frame):
        runtime.request_stop()

    previous = {sig: signal.signal(sig, stop) for sig in (signal.SIGINT, signal.SIGTERM)}
    lines = _banner(args, sysid, plans, args.speed, where)
    if args.signing_key is not None:
        state = "on" if signing.active else "off until SETUP_SIGNING"
        lines.insert(-1, f"  MAVLink 2 signing {state} (key file {args.signing_key}); MAVSDK needs signing off")
    print("\n".join(lines), flush=True)
    try:
        stats = runtime.run()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        for port in ports:
            try:
                port.close()
            except Exception as exc:  # closing must not hide the summary
                print(f"mavquad run: closing {type(port).__name__}: {exc}", file=sys.stderr)
        if saver is not None:
            saver.close()       # a clean exit writes the last values
    snap = vehicle.snapshot()
    print(
        f"mavquad run: sim {stats.sim_time_s:.2f} s in {stats.wall_time_s:.2f} s wall "
        f"(real-time factor {stats.realtime_factor:.2f}, cpu {stats.cpu_fraction:.0%}, stalls {stats.stalls}); "
        f"{bridge.summary()}; commands_rejected={snap.counters.commands_rejected}",
        flush=True,
    )
    if saver is not None:
        print(f"mavquad run: {saver.stats.summary()} ({params_file.path})", flush=True)
    return 0
