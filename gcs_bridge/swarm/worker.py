"""One swarm worker: a batch of whole vehicles in one process, on one clock.

The worker steps a :class:`~vehicle.fleet.Fleet` with the same
:class:`~vehicle.runtime.Runtime` that paces ``mavquad run``, and gives every
vehicle what ``mavquad run`` gives its one: its sysid and uid, its GCS and
API links on the swarm layout's ports, every MAVLink service, the offboard
rules and failsafes, and its zenoh keys. One MAVLink Port serves all the
worker's vehicles (one selector), one zenoh session mirrors them all.

:func:`swarm_worker` has the signature of :mod:`gcs_bridge.swarm.placement`'s
workers, so the same function runs in a spawned process on this machine or in
a Ray actor on another. Its spec is a plain JSON-able dict
(:func:`worker_spec` builds it); it reports ``{"kind": "bound", "vehicles":
[manifest entries]}`` once every port is bound, and returns its summary.
"""

from __future__ import annotations

import dataclasses
import signal
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

LOOPBACK = "127.0.0.1"


def worker_spec(*, worker: int, instances: Sequence[int], speed: float | None, duration_s: float | None,
                rate_cap_hz: float | None, seed: int, bind: str | None, gcs_host: str,
                home: tuple[float, float, float], zenoh: dict | None, airframe: str | None,
                params: Sequence[tuple[str, float]], params_dir: str | None = None,
                signing_key: str | None = None) -> dict:
    """The JSON-able spec of one worker. ``bind`` None: the address Ray placed the
    worker on (its node's IP), or loopback for a local process. ``params_dir``:
    each vehicle keeps its parameters in ``<dir>/vehicle-<id>.params``.
    ``signing_key``: the swarm's key file (its path: the key itself never
    travels in a spec; a Ray node needs the file at the same path)."""
    return {
        "worker": worker, "instances": list(instances), "speed": speed, "duration_s": duration_s,
        "rate_cap_hz": rate_cap_hz, "seed": seed, "bind": bind, "gcs_host": gcs_host, "home": list(home),
        "zenoh": zenoh, "airframe": airframe, "params": [list(p) for p in params],
        "params_dir": params_dir, "signing_key": signing_key,
    }


class StopPort:
    """A runtime Port with no sockets: asks the runtime to stop once ``should_stop()``
    turns true (the caller's stop request, or the parent process gone)."""

    def __init__(self, should_stop: Callable[[], bool]) -> None:
        self._should_stop = should_stop
        self.runtime_stop: Callable[[], None] = lambda: None    # the runtime's request_stop, once it exists

    def deadline(self) -> float | None:
        return None

    def on_timer(self, sim) -> None:
        pass

    def poll(self, sim, timeout_s: float) -> bool:
        if self._should_stop():
            self.runtime_stop()
        return False

    def close(self) -> None:
        pass


def _stop_on_signals() -> list[int]:
    """SIGINT and SIGTERM (Ctrl-C reaches the whole process group) become a clean
    stop, so the worker still returns its summary. Only a process's main thread
    can set handlers: a Ray actor's thread keeps Ray's and relies on should_stop."""
    received: list[int] = []
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda signum, frame: received.append(signum))
    return received


def _parameter_stores(instances: Sequence[int], params: dict[str, float], params_dir: str | None):
    """One ParameterStore per vehicle, with the run's ``params`` on top; with a
    ``params_dir``, each loaded from (or created as) its own file and saved by one
    saver for the whole worker, which coalesces every vehicle's changes."""
    from vehicle.params import ParameterStore

    if params_dir is None:
        return [ParameterStore(params) for _ in instances], None
    from pathlib import Path

    from gcs_bridge.mavlink.layout import addressing
    from vehicle.params_file import ParamsFile, open_store, vehicle_params_path
    from vehicle.params_saver import ParamsSaver

    Path(params_dir).mkdir(parents=True, exist_ok=True)
    files = [ParamsFile(vehicle_params_path(params_dir, addressing(i).vehicle_id), addressing(i).sysid)
             for i in instances]
    stores = [open_store(f, params)[0] for f in files]    # ParamsFileError names the file and line
    saver = ParamsSaver()
    for store, f in zip(stores, files):
        saver.attach(store, f, written=True)
    return stores, saver


def swarm_worker(spec: dict, emit: Callable[[dict], None], should_stop: Callable[[], bool]) -> dict:
    """Run one worker's vehicles until the spec's duration or a stop request."""
    from gcs_bridge.mavlink.layout import addressing
    from gcs_bridge.mavlink.link import MavlinkBridge, SwarmMember
    from gcs_bridge.mavlink.signing import swarm_signings
    from vehicle.airframe import DEFAULT_AIRFRAME, load_airframe
    from vehicle.fleet import Fleet
    from vehicle.runtime import Runtime, describe_stall

    instances: list[int] = spec["instances"]
    worker = spec["worker"]
    host = spec["bind"] or spec.get("placement", {}).get("node_ip") or LOOPBACK
    gcs_host = spec["gcs_host"]
    home = tuple(spec["home"])
    airframe = DEFAULT_AIRFRAME if spec["airframe"] is None else load_airframe(spec["airframe"])
    params = dict(spec["params"])
    stores, saver = _parameter_stores(instances, params, spec.get("params_dir"))
    fleet = Fleet(len(instances), airframe, stores, seeds=[spec["seed"] + i for i in instances])
    signings = swarm_signings(spec.get("signing_key"), len(instances))   # one key for the swarm, a state each
    members = []
    for k, instance in enumerate(instances):
        member = dataclasses.replace(SwarmMember.for_instance(fleet.vehicle(k), instance, bind_host=host, home=home),
                                     signing=signings[k])
        if gcs_host != LOOPBACK:   # the ground station lives on another machine: send there
            plans = tuple(dataclasses.replace(p, destination=(gcs_host, p.destination[1]))
                          if p.destination is not None else p for p in member.plans)
            member = dataclasses.replace(member, plans=plans)
        members.append(member)
    try:
        bridge = MavlinkBridge.open_swarm(members, rate_cap_hz=spec["rate_cap_hz"])
    except OSError as exc:
        raise OSError(exc.errno, f"worker {worker} on {host}: cannot bind its vehicles' MAVLink ports "
                                 f"({exc.strerror or exc}); is another swarm or vehicle using instances "
                                 f"{instances[0]}..{instances[-1]}?") from None
    ports: list[Any] = [bridge]
    mirror = None
    zenoh = spec["zenoh"]
    if zenoh is not None:
        from gcs_bridge.zenoh.keys import VehicleIdentity
        from gcs_bridge.zenoh.mirror import MirroredVehicle, ZenohMirror
        from gcs_bridge.zenoh.session import ZenohOptions
        from gcs_bridge.zenoh.signing_gate import SignedOnlyCommands

        options = ZenohOptions(mode=zenoh["mode"], listen=tuple(zenoh["listen"]), connect=tuple(zenoh["connect"]),
                               prefix=zenoh["prefix"])
        mirrored = [MirroredVehicle(VehicleIdentity.of_instance(i), SignedOnlyCommands(m.vehicle, m.signing), m.messages)
                    for i, m in zip(instances, members)]
        mirror = ZenohMirror(options, mirrored, worker=f"w{worker}",
                             log=lambda text: emit({"kind": "log", "text": f"worker {worker}: {text}"}))
        if mirror.start():      # the MAVLink bridge stays first: it alone waits on input
            ports.append(mirror)
        else:
            mirror = None
    signalled = _stop_on_signals()
    stop_port = StopPort(lambda: should_stop() or bool(signalled))
    def stalled(sim_s: float, behind_s: float, gap_s: float) -> None:
        emit({"kind": "log", "text": f"worker {worker}: {describe_stall(sim_s, behind_s, gap_s)}"})

    runtime = Runtime(fleet, [*ports, stop_port], speed=spec["speed"], duration_s=spec["duration_s"],
                      on_stall=stalled)
    stop_port.runtime_stop = runtime.request_stop
    vehicles = []
    for k, instance in enumerate(instances):
        a = addressing(instance)
        vehicles.append({
            "instance": instance, "sysid": a.sysid, "network": a.network, "gcs_port": a.gcs_bind,
            "api_port": a.api_bind, "gcs_dest": a.gcs_dest, "api_dest": a.api_dest,
            "zenoh_key": f"{spec['zenoh']['prefix']}/{a.vehicle_id}" if spec["zenoh"] else None,
            "worker": worker, "host": host, "signing": members[k].signing.active,
        })
    emit({"kind": "bound", "vehicles": vehicles,
          "zenoh_listen": list(zenoh["listen"]) if mirror is not None else []})
    t0 = time.monotonic()
    try:
        stats = runtime.run()
    finally:
        for port in ports:
            try:
                port.close()
            except Exception as exc:  # closing must not hide the summary
                emit({"kind": "log", "text": f"worker {worker}: closing {type(port).__name__}: {exc}"})
        if saver is not None:
            saver.close()      # a clean stop writes every vehicle's last values
    counters = bridge.totals()
    return {
        "worker": worker, "vehicles": len(instances), "host": host,
        "sim_s": stats.sim_time_s, "wall_s": stats.wall_time_s, "cpu_s": stats.cpu_time_s,
        "stalls": stats.stalls, "max_lag_s": stats.max_lag_s, "max_gap_s": stats.max_gap_s, "steps": stats.steps,
        "run_wall_s": time.monotonic() - t0, "mavlink": counters, "decisions": fleet.decisions,
        "params_saves": saver.stats.saves if saver is not None else 0,
    }
