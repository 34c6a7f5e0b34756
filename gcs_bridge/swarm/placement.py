"""Place swarm workers: local processes (spawn) or Ray actors spread over machines.

A swarm worker is an importable function with one signature for both backends::

    def worker(spec: dict, emit: Callable[[dict], None], should_stop: Callable[[], bool]) -> dict

``spec`` is the caller's JSON-able dict plus a ``"placement"`` entry that the
backend adds: ``{"index", "count", "backend", "node_ip"}``, so a worker knows
which address of its machine to bind. ``emit(report)`` streams a JSON-able dict
back to the caller; ``should_stop()`` turns true when the caller asks the workers
to stop (or, for a process, when its parent has gone). The return value is the
worker's result.

Two backends, one interface (:class:`Workers`):

- :class:`ProcessWorkers`: one ``multiprocessing`` process per worker, started
  with the ``spawn`` context (zenoh sessions must never be forked), a pipe back
  to the caller, a shared flag for stop.
- :class:`RayWorkers`: one Ray actor per worker, in its own worker process on its
  node, in a placement group with strategy ``SPREAD`` (one bundle per worker) so
  the workers land on as many nodes as the cluster has room on. The function
  runs in a thread of the actor; the caller long-polls each actor for its
  events. :func:`connect_ray` joins a cluster by address, or starts a small
  local Ray on 127.0.0.1 (``"local"``).

The caller sees one stream of events, plain dicts with ``worker`` (the index),
``kind`` and ``node_ip``:

``started`` (``pid``, ``hostname``; always before the function runs), ``report``
(``report``: what the worker emitted), and one terminal event per worker:
``done`` (``result``), ``failed`` (``error``, ``traceback``: the function
raised), ``died`` (``error``: the process or actor vanished, or stopped
answering), ``killed`` (the caller killed it, e.g. after its stop grace).
A process's reports reach the caller as they are emitted; an actor's wait in
the actor for the next poll, so the last ones before an actor dies can be lost.

Every wait is bounded: a dead process is seen as the end of its pipe, a dead
actor as Ray's ActorDiedError on the pending poll, and an actor that holds a
poll for longer than ``answer_timeout_s`` beyond the long-poll period is
declared dead and killed, so no call here hangs on a lost node.

Ray is optional (``pip install -e '.[cluster]'``) and imported only by the Ray
backend.
"""

from __future__ import annotations

import collections
import importlib
import json
import multiprocessing
import os
import secrets
import signal
import socket
import sys
import threading
import time
import traceback
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from multiprocessing.connection import wait as wait_for_connections
from typing import Any

WorkerFn = Callable[[dict, Callable[[dict], None], Callable[[], bool]], dict]
Event = dict[str, Any]

STARTED, REPORT, DONE, FAILED, DIED, KILLED = "started", "report", "done", "failed", "died", "killed"
TERMINAL = frozenset({DONE, FAILED, DIED, KILLED})

LOCAL = "local"
LOOPBACK = "127.0.0.1"
POLL_S = 0.5                  # default wait of one poll()
JOIN_S = 5.0                  # a process that closed its pipe gets this long to exit
MAX_EVENTS_PER_ANSWER = 1000  # per worker and poll: bounds one poll's work
MAX_BUFFERED_EVENTS = 10_000  # per Ray actor; further reports are counted and dropped
MAX_POLLS = 1_000_000         # events(): a hard bound besides its time limit
ERROR_CHARS = 2000            # of an error message or traceback carried in an event


class PlacementError(RuntimeError):
    """Workers could not be placed (no Ray, no room in the cluster, a bad worker reference)."""


# ---- the worker side, shared by both backends --------------------------------------------


def worker_ref(fn: WorkerFn | str) -> str:
    """``"package.module:function"`` for a function the workers can import."""
    if isinstance(fn, str):
        module, sep, name = fn.partition(":")
        if not sep or not module or not name:
            raise PlacementError(f"worker reference {fn!r}: expected 'package.module:function'")
        return fn
    module = getattr(fn, "__module__", None)
    name = getattr(fn, "__qualname__", None)
    if not module or not name or module == "__main__" or "<" in name:
        raise PlacementError(
            f"worker function {fn!r} is not importable by name (defined in __main__, nested, or a lambda); "
            "define it at the top of a module the workers can import"
        )
    return f"{module}:{name}"


def resolve_worker(ref: str, import_paths: Sequence[str] = ()) -> WorkerFn:
    """Import the function that ``ref`` names, with ``import_paths`` put first on sys.path."""
    for path in reversed([str(p) for p in import_paths]):
        if path not in sys.path:
            sys.path.insert(0, path)
    module_name, _, qualname = worker_ref(ref).partition(":")
    try:
        obj: Any = importlib.import_module(module_name)
        for part in qualname.split("."):
            obj = getattr(obj, part)
    except (ImportError, AttributeError) as exc:
        raise PlacementError(f"cannot import worker {ref}: {type(exc).__name__}: {exc}") from exc
    if not callable(obj):
        raise PlacementError(f"worker {ref} is a {type(obj).__name__}, not a function")
    return obj


def _json_copy(value: Any, what: str) -> Any:
    """The value as JSON would carry it (tuples become lists); TypeError names ``what``."""
    try:
        return json.loads(json.dumps(value, allow_nan=False))
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{what} is not plain JSON: {exc}") from None


def _checked_specs(specs: Sequence[Mapping[str, Any]]) -> list[dict]:
    out = []
    for i, spec in enumerate(specs):
        if not isinstance(spec, Mapping):
            raise PlacementError(f"spec {i} is a {type(spec).__name__}, not a dict")
        if "placement" in spec:
            raise PlacementError(f"spec {i}: the key 'placement' is the backend's (index, count, backend, node_ip)")
        try:
            out.append(_json_copy(dict(spec), f"spec {i}"))
        except TypeError as exc:
            raise PlacementError(str(exc)) from None
    if not out:
        raise PlacementError("no specs: nothing to place")
    return out


def _short(text: str) -> str:
    return text if len(text) <= ERROR_CHARS else text[: ERROR_CHARS - 3] + "..."


def _run_worker(ref: str, import_paths: Sequence[str], spec: dict,
                emit: Callable[[dict], None], should_stop: Callable[[], bool]) -> tuple[str, dict]:
    """Run the function; the terminal event's kind and fields. Never raises."""
    try:
        fn = resolve_worker(ref, import_paths)
        result = fn(spec, emit, should_stop)
        if not isinstance(result, dict):
            raise TypeError(f"worker {ref} returned a {type(result).__name__}, not a dict")
        return DONE, {"result": _json_copy(result, f"the result of {ref}")}
    except BaseException as exc:  # SystemExit and KeyboardInterrupt end a worker too: report them
        return FAILED, {"error": _short(f"{type(exc).__name__}: {exc}"), "traceback": _short(traceback.format_exc())}


def _reporter(emit_event: Callable[..., None]) -> Callable[[dict], None]:
    def emit(report: dict) -> None:
        if not isinstance(report, dict):
            raise TypeError(f"emit() takes a dict, not a {type(report).__name__}")
        emit_event(REPORT, report=_json_copy(report, "the report"))
    return emit


# ---- what the caller holds ------------------------------------------------------------------


@dataclass
class WorkerOutcome:
    """What the caller knows about one worker; ``status`` is None while it runs."""

    index: int
    status: str | None = None
    node_ip: str | None = None
    pid: int | None = None
    hostname: str | None = None
    result: dict | None = None
    error: str | None = None
    reports: int = 0
    last_report: dict | None = None

    def as_dict(self) -> dict:
        return asdict(self)


class Workers:
    """W placed workers and their event stream; see the module docstring.

    Use from one thread, as a context manager (or call :meth:`close`): whatever
    still runs at the end is killed. ``outcomes`` always holds what is known.
    """

    backend = ""

    def __init__(self, count: int) -> None:
        self.outcomes: list[WorkerOutcome] = [WorkerOutcome(i) for i in range(count)]
        self._backlog: list[Event] = []      # recorded outside poll (by kill): poll hands them out first
        self._closed = False

    def __len__(self) -> int:
        return len(self.outcomes)

    def __enter__(self) -> "Workers":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def running(self) -> list[int]:
        """Indices of the workers without a terminal event yet."""
        return [o.index for o in self.outcomes if o.status is None]

    def _record(self, event: Event) -> Event:
        o = self.outcomes[event["worker"]]
        kind = event["kind"]
        if event.get("node_ip"):
            o.node_ip = event["node_ip"]
        if kind == STARTED:
            o.pid, o.hostname = event.get("pid"), event.get("hostname")
        elif kind == REPORT:
            o.reports += 1
            o.last_report = event.get("report")
        elif kind in TERMINAL and o.status is None:
            o.status = kind
            o.result = event.get("result")
            o.error = event.get("error")
        return event

    def poll(self, timeout_s: float = POLL_S) -> list[Event]:
        """The events that arrived, waiting at most ``timeout_s`` for the first."""
        events, self._backlog = self._backlog, []
        if not self.running:
            return events
        return events + self._poll(0.0 if events else timeout_s)

    def _poll(self, timeout_s: float) -> list[Event]:
        raise NotImplementedError

    def events(self, timeout_s: float, poll_s: float = POLL_S) -> Iterator[Event]:
        """Events as they come, until every worker has ended or ``timeout_s`` passed."""
        end = time.monotonic() + timeout_s
        for _ in range(MAX_POLLS):
            left = end - time.monotonic()
            if not (self.running or self._backlog) or left <= 0:
                return
            yield from self.poll(min(poll_s, left))

    def wait(self, timeout_s: float) -> list[WorkerOutcome]:
        """Let the workers run until all have ended or ``timeout_s`` passed; the outcomes."""
        for _ in self.events(timeout_s):
            pass
        return self.outcomes

    def request_stop(self) -> None:
        """Make every worker's ``should_stop()`` true; returns at once."""
        raise NotImplementedError

    def kill(self, index: int) -> None:
        """End worker ``index`` now; its terminal event (``killed``, unless it had
        ended) comes with the next poll."""
        raise NotImplementedError

    def stop(self, grace_s: float = 10.0) -> list[WorkerOutcome]:
        """Ask every worker to stop, wait up to ``grace_s`` for them, kill the rest;
        the outcomes. The events on the way are consumed: :meth:`stopping` yields them."""
        for _ in self.stopping(grace_s):
            pass
        return self.outcomes

    def stopping(self, grace_s: float = 10.0) -> Iterator[Event]:
        """:meth:`stop`, yielding the events on the way, the ``killed`` ones last."""
        self.request_stop()
        yield from self.events(grace_s)
        for index in self.running:
            self.kill(index)
        yield from self.poll(0.0)

    def close(self) -> None:
        """Kill what still runs and free the backend's resources; idempotent."""
        raise NotImplementedError


# ---- backend 1: local processes ---------------------------------------------------------------


def _process_main(index: int, ref: str, import_paths: list[str], spec: dict, conn, stop_flag,
                  parent_pid: int) -> None:
    """Entry point of a worker process (spawned: imports this module afresh)."""
    node_ip = spec["placement"]["node_ip"]

    def send(kind: str, **fields) -> None:
        conn.send_bytes(json.dumps({"worker": index, "kind": kind, "node_ip": node_ip, **fields}).encode())

    def should_stop() -> bool:
        return bool(stop_flag.value) or os.getppid() != parent_pid

    try:
        send(STARTED, pid=os.getpid(), hostname=socket.gethostname())
        kind, fields = _run_worker(ref, import_paths, spec, _reporter(send), should_stop)
        send(kind, **fields)
    except (BrokenPipeError, EOFError, OSError):
        pass            # the caller has gone: nobody to report to
    finally:
        conn.close()


class ProcessWorkers(Workers):
    """One spawned process per spec on this machine; ``node_ip`` is the address its
    workers are told to use (loopback unless given)."""

    backend = "process"

    def __init__(self, fn: WorkerFn | str, specs: Sequence[Mapping[str, Any]], *,
                 import_paths: Sequence[str] = (), node_ip: str = LOOPBACK) -> None:
        specs = _checked_specs(specs)
        ref = worker_ref(fn)
        resolve_worker(ref, import_paths)          # a typo fails here, not in W processes
        super().__init__(len(specs))
        ctx = multiprocessing.get_context("spawn")
        self._procs: list[Any] = []
        self._conns: list[Any] = []
        self._flags: list[Any] = []
        self._killed: set[int] = set()
        try:
            for i, spec in enumerate(specs):
                spec["placement"] = {"index": i, "count": len(specs), "backend": self.backend, "node_ip": node_ip}
                reader, writer = ctx.Pipe(duplex=False)
                flag = ctx.RawValue("b", 0)    # no lock: a killed worker cannot leave it held
                proc = ctx.Process(target=_process_main, name=f"swarm-worker-{i}", daemon=True,
                                   args=(i, ref, [str(p) for p in import_paths], spec, writer, flag, os.getpid()))
                proc.start()
                writer.close()                 # the child holds the only writer: its end is our EOF
                self._procs.append(proc)
                self._conns.append(reader)
                self._flags.append(flag)
        except BaseException:
            self.close()
            raise

    def _poll(self, timeout_s: float) -> list[Event]:
        open_conns = {conn: i for i, conn in enumerate(self._conns) if conn is not None}
        if not open_conns:
            return []
        events: list[Event] = []
        for conn in wait_for_connections(list(open_conns), timeout=max(0.0, timeout_s)):
            i = open_conns[conn]
            for _ in range(MAX_EVENTS_PER_ANSWER):
                try:
                    if not conn.poll():
                        break
                    data = conn.recv_bytes()
                except (EOFError, OSError):
                    events.extend(self._ended(i))
                    break
                events.append(self._record(json.loads(data)))
        return events

    def _ended(self, i: int) -> list[Event]:
        """Worker i closed its pipe: reap it; a died/killed event if it never said how it ended."""
        self._conns[i].close()
        self._conns[i] = None
        proc = self._procs[i]
        proc.join(JOIN_S)
        if proc.exitcode is None:                  # closed its pipe but lingers: end it
            proc.kill()
            proc.join(JOIN_S)
        if self.outcomes[i].status is not None:
            return []
        code = proc.exitcode
        if i in self._killed:
            return [self._record({"worker": i, "kind": KILLED, "node_ip": self.outcomes[i].node_ip,
                                  "error": f"killed by the caller (exit code {code})"})]
        return [self._record({"worker": i, "kind": DIED, "node_ip": self.outcomes[i].node_ip,
                              "error": f"worker process {proc.pid} ended without a result: {_describe_exit(code)}"})]

    def request_stop(self) -> None:
        for flag in self._flags:
            flag.value = 1

    def kill(self, index: int) -> None:
        proc = self._procs[index]
        if proc.exitcode is None:
            self._killed.add(index)
            proc.kill()
            proc.join(JOIN_S)
        conn = self._conns[index]
        for _ in range(MAX_EVENTS_PER_ANSWER):     # what it said before it died, then its end
            if self._conns[index] is None:
                break
            try:
                if not conn.poll(JOIN_S):
                    break
                self._backlog.append(self._record(json.loads(conn.recv_bytes())))
            except (EOFError, OSError):
                self._backlog.extend(self._ended(index))

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for i, proc in enumerate(self._procs):
            if proc.exitcode is None:
                self._killed.add(i)
                proc.kill()
        for i, proc in enumerate(self._procs):
            proc.join(JOIN_S)
            if self._conns[i] is not None:
                self._conns[i].close()
                self._conns[i] = None
            try:
                proc.close()
            except ValueError:                     # still running after SIGKILL and JOIN_S: leave it
                pass


def _describe_exit(code: int | None) -> str:
    if code is None:
        return "still running"
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit code {code}"


# ---- backend 2: Ray actors ----------------------------------------------------------------------


def _import_ray():
    try:
        import ray
    except ImportError:
        raise PlacementError("the Ray backend needs Ray: pip install -e '.[cluster]'") from None
    return ray


@dataclass
class RayConnection:
    """This process's link to a Ray cluster; close() disconnects (and stops a local one)."""

    address: str
    node_ip: str
    local: bool
    _restore_env: dict[str, str | None] = field(default_factory=dict, repr=False)
    _restore_cluster_flag: bool | None = field(default=None, repr=False)
    _restore_sigterm: Any = field(default=None, repr=False)

    def close(self) -> None:
        ray = _import_ray()
        try:
            if ray.is_initialized():
                ray.shutdown()
        finally:
            if self._restore_sigterm is not None and threading.current_thread() is threading.main_thread():
                signal.signal(signal.SIGTERM, self._restore_sigterm)   # ray.init replaced it
                self._restore_sigterm = None
            for name, value in self._restore_env.items():
                if value is None:
                    os.environ.pop(name, None)
                else:
                    os.environ[name] = value
            self._restore_env = {}
            if self._restore_cluster_flag is not None:
                from ray._private import ray_constants
                ray_constants.ENABLE_RAY_CLUSTER = self._restore_cluster_flag
                self._restore_cluster_flag = None

    def __enter__(self) -> "RayConnection":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def connect_ray(address: str = LOCAL, *, num_cpus: int = 2, object_store_mb: int = 80,
                temp_dir: str | None = None, node_ip_address: str | None = None,
                log_to_driver: bool = True) -> RayConnection:
    """Join the Ray cluster at ``address`` ("host:port", "auto"), or start a local one.

    ``"local"`` starts a small Ray on 127.0.0.1 for this process only, fit for a
    shared 2-core machine: ``num_cpus`` logical CPUs, an object store of
    ``object_store_mb`` MiB (Ray's minimum is 75), no dashboard, no usage stats.
    Ray binds a local node to the machine's outward address even when given
    127.0.0.1, unless its multi-node support is off, so that is turned off for
    this cluster's life (its one effect is where the node binds). Token
    authentication stays on, with a token made for this cluster and held in the
    environment, so nothing is written to ~/.ray.
    ``node_ip_address`` is this process's address on a multi-homed machine.
    """
    ray = _import_ray()
    if ray.is_initialized():
        raise PlacementError("this process is already connected to Ray; close that connection first")
    local = address == LOCAL
    env: dict[str, str] = {"RAY_USAGE_STATS_ENABLED": os.environ.get("RAY_USAGE_STATS_ENABLED", "0")}
    if local:
        env["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"   # read by Ray's processes: bind loopback
        if not {"RAY_AUTH_MODE", "RAY_AUTH_TOKEN", "RAY_AUTH_TOKEN_PATH"} & set(os.environ):
            # ray.init turns token mode on for a new local cluster (and sets RAY_AUTH_MODE);
            # with a token in the environment it writes none to ~/.ray
            env["RAY_AUTH_TOKEN"] = secrets.token_hex(32)
    restore = {name: os.environ.get(name) for name in (*env, "RAY_AUTH_MODE")}
    conn = RayConnection(address=address, node_ip="", local=local, _restore_env=restore,
                         _restore_sigterm=signal.getsignal(signal.SIGTERM))
    os.environ.update(env)
    try:
        kwargs: dict[str, Any] = {"log_to_driver": log_to_driver, "namespace": "mavquad"}
        if local:
            from ray._private import ray_constants      # this process read the flag when it imported ray
            conn._restore_cluster_flag = ray_constants.ENABLE_RAY_CLUSTER
            ray_constants.ENABLE_RAY_CLUSTER = False
            kwargs.update(num_cpus=num_cpus, include_dashboard=False, object_store_memory=object_store_mb << 20,
                          _node_ip_address=LOOPBACK)
            if temp_dir is not None:
                kwargs["_temp_dir"] = temp_dir
        elif node_ip_address is not None:
            kwargs["_node_ip_address"] = node_ip_address
        ray.init(address="local" if local else address, **kwargs)
        conn.node_ip = ray.util.get_node_ip_address()
        if local and conn.node_ip != LOOPBACK:
            raise PlacementError(f"the local Ray bound {conn.node_ip}, not {LOOPBACK}")
        return conn
    except BaseException:
        conn.close()
        raise


class _RayWorker:
    """The actor: runs the worker function in a thread of its own process and keeps
    its events until the caller's next poll fetches them."""

    def __init__(self, index: int, ref: str, import_paths: list[str]) -> None:
        import ray

        self._index, self._ref, self._import_paths = index, ref, import_paths
        self._node_ip = ray.util.get_node_ip_address()
        self._lock = threading.Condition()
        self._events: collections.deque[Event] = collections.deque()
        self._first_seq = 0         # sequence number of _events[0]
        self._dropped = 0
        self._stop = threading.Event()
        self._spec: dict = {}
        self._thread: threading.Thread | None = None

    def _push(self, kind: str, **fields) -> None:
        with self._lock:
            if kind == REPORT and len(self._events) >= MAX_BUFFERED_EVENTS:
                self._dropped += 1
                return
            if kind in TERMINAL and self._dropped:
                fields["dropped_reports"] = self._dropped
            self._events.append({"worker": self._index, "kind": kind, "node_ip": self._node_ip, **fields})
            self._lock.notify_all()

    def start(self, spec: dict) -> dict:
        """Say where this worker is; the function runs only at :meth:`run`, so the
        caller knows the worker's node and pid even if the function crashes it."""
        import ray

        self._spec = dict(spec, placement=dict(spec["placement"], node_ip=self._node_ip))
        self._push(STARTED, pid=os.getpid(), hostname=socket.gethostname(),
                   node_id=ray.get_runtime_context().get_node_id())
        return self.poll(0, 0.0)

    def run(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name=f"swarm-worker-{self._index}", daemon=True)
            self._thread.start()

    def _run(self) -> None:
        kind, fields = _run_worker(self._ref, self._import_paths, self._spec, _reporter(self._push), self._stop.is_set)
        self._push(kind, **fields)

    def poll(self, cursor: int, wait_s: float) -> dict:
        """Events from sequence number ``cursor`` on (those before it were delivered),
        waiting up to ``wait_s`` for one."""
        with self._lock:
            while self._events and self._first_seq < cursor:
                self._events.popleft()
                self._first_seq += 1
            if not self._events and wait_s > 0:
                self._lock.wait(wait_s)
            events = [self._events[i] for i in range(min(len(self._events), MAX_EVENTS_PER_ANSWER))]
            return {"events": events, "cursor": self._first_seq + len(events)}

    def stop(self) -> None:
        self._stop.set()


_ACTOR_CLASS: Any = None


def _ray_actor_class(ray):
    """The Ray actor class for _RayWorker, made once per process."""
    global _ACTOR_CLASS
    if _ACTOR_CLASS is None:
        _ACTOR_CLASS = ray.remote(_RayWorker)
    return _ACTOR_CLASS


class RayWorkers(Workers):
    """One Ray actor per spec, in a placement group of one bundle per worker
    (``{"CPU": cpus_per_worker}``) with ``strategy`` (SPREAD: on as many nodes as
    fit; STRICT_SPREAD: one node each or fail; PACK).

    Connects to Ray first if this process is not connected (``address``, default
    a local Ray, see :func:`connect_ray`), and then disconnects at close.
    """

    backend = "ray"
    LONG_POLL_S = 0.5               # an actor holds a poll this long when it has nothing to say

    def __init__(self, fn: WorkerFn | str, specs: Sequence[Mapping[str, Any]], *,
                 import_paths: Sequence[str] = (), strategy: str = "SPREAD", cpus_per_worker: float = 1.0,
                 ready_timeout_s: float = 60.0, answer_timeout_s: float = 30.0,
                 address: str | None = None, **connect_options: Any) -> None:
        ray = _import_ray()
        from ray.util.placement_group import placement_group, remove_placement_group
        from ray.util.scheduling_strategies import PlacementGroupSchedulingStrategy

        specs = _checked_specs(specs)
        ref = worker_ref(fn)
        resolve_worker(ref, import_paths)
        super().__init__(len(specs))
        self._answer_timeout_s = answer_timeout_s
        self._connection = None if ray.is_initialized() else connect_ray(address or LOCAL, **connect_options)
        self._actors: list[Any] = []
        self._pending: list[Any] = []
        self._since: list[float] = []
        self._cursor = [0] * len(specs)
        self._running_fn = [False] * len(specs)
        self._remove_pg = remove_placement_group
        self._pg = placement_group([{"CPU": cpus_per_worker}] * len(specs), strategy=strategy)
        try:
            try:
                ray.get(self._pg.ready(), timeout=ready_timeout_s)
            except ray.exceptions.GetTimeoutError:
                raise PlacementError(
                    f"no room for {len(specs)} workers of {cpus_per_worker:g} CPU ({strategy}) within "
                    f"{ready_timeout_s:g} s; the cluster has {ray.available_resources().get('CPU', 0):g} CPUs free "
                    f"on {sum(1 for n in ray.nodes() if n.get('Alive'))} live nodes"
                ) from None
            actor_class = _ray_actor_class(ray)
            for i, spec in enumerate(specs):
                spec["placement"] = {"index": i, "count": len(specs), "backend": self.backend, "node_ip": None}
                actor = actor_class.options(
                    num_cpus=cpus_per_worker, max_concurrency=3, max_restarts=0, max_task_retries=0,
                    scheduling_strategy=PlacementGroupSchedulingStrategy(self._pg, placement_group_bundle_index=i),
                ).remote(i, ref, [str(p) for p in import_paths])
                self._actors.append(actor)
                self._pending.append(actor.start.remote(spec))
                self._since.append(time.monotonic())
        except BaseException:
            self.close()
            raise

    def _poll(self, timeout_s: float) -> list[Event]:
        ray = _import_ray()
        now = time.monotonic()
        for i in self.running:
            if self._pending[i] is None:
                self._pending[i] = self._actors[i].poll.remote(self._cursor[i], self.LONG_POLL_S)
                self._since[i] = now
        waiting = {self._pending[i]: i for i in self.running if self._pending[i] is not None}
        if not waiting:
            return []
        ready, rest = ray.wait(list(waiting), num_returns=1, timeout=max(0.0, timeout_s))
        if ready and rest:
            more, _ = ray.wait(rest, num_returns=len(rest), timeout=0)
            ready += more
        events: list[Event] = []
        for ref in ready:
            i = waiting[ref]
            self._pending[i] = None
            try:
                answer = ray.get(ref, timeout=self._answer_timeout_s)
            except ray.exceptions.RayActorError as exc:
                events.append(self._lost(i, f"Ray actor died: {_first_lines(exc)}"))
                continue
            except Exception as exc:  # the poll itself failed: the actor is no longer usable
                events.append(self._lost(i, f"{type(exc).__name__}: {_first_lines(exc)}"))
                continue
            self._cursor[i] = answer["cursor"]
            events.extend(self._record(ev) for ev in answer["events"])
            if not self._running_fn[i]:       # start() has answered: now run the function
                self._actors[i].run.remote()
                self._running_fn[i] = True
        limit = self.LONG_POLL_S + self._answer_timeout_s
        for i in self.running:
            if self._pending[i] is not None and time.monotonic() - self._since[i] > limit:
                events.append(self._lost(i, f"no answer from the actor for {limit:g} s"))
        return events

    def _lost(self, i: int, reason: str, kind: str = DIED) -> Event:
        ray = _import_ray()
        self._pending[i] = None
        try:
            ray.kill(self._actors[i], no_restart=True)
        except Exception:
            pass
        return self._record({"worker": i, "kind": kind, "node_ip": self.outcomes[i].node_ip, "error": reason})

    def request_stop(self) -> None:
        for i in self.running:
            self._actors[i].stop.remote()      # fire and forget: a dead actor shows in poll

    def kill(self, index: int) -> None:
        if self.outcomes[index].status is None:
            self._backlog.append(self._lost(index, "killed by the caller", KILLED))

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            ray = _import_ray()
            if ray.is_initialized():
                for actor in self._actors:
                    try:
                        ray.kill(actor, no_restart=True)
                    except Exception:
                        pass
                try:
                    self._remove_pg(self._pg)
                except Exception:
                    pass
        finally:
            if self._connection is not None:
                self._connection.close()


def _first_lines(exc: BaseException, lines: int = 3) -> str:
    return _short(" ".join(str(exc).strip().splitlines()[:lines]))


# ---- one entry point -------------------------------------------------------------------------


BACKENDS: dict[str, type[Workers]] = {"process": ProcessWorkers, "ray": RayWorkers}


def place_workers(fn: WorkerFn | str, specs: Sequence[Mapping[str, Any]], *, backend: str = "process",
                  **options: Any) -> Workers:
    """Start one worker per spec on ``backend`` ("process" or "ray"); options go to its class."""
    try:
        cls = BACKENDS[backend]
    except KeyError:
        raise PlacementError(f"backend must be one of {', '.join(BACKENDS)}, not {backend!r}") from None
    return cls(fn, specs, **options)


def run_workers(fn: WorkerFn | str, specs: Sequence[Mapping[str, Any]], *, backend: str = "process",
                timeout_s: float = 60.0, stop_grace_s: float = 10.0,
                on_event: Callable[[Event], None] | None = None, **options: Any) -> list[WorkerOutcome]:
    """Place the workers, pass each event to ``on_event``, and return their outcomes
    once all have ended, or after ``timeout_s`` (then they are stopped, and killed
    after ``stop_grace_s``)."""
    with place_workers(fn, specs, backend=backend, **options) as workers:
        for event in workers.events(timeout_s):
            if on_event is not None:
                on_event(event)
        for event in workers.stopping(stop_grace_s):
            if on_event is not None:
                on_event(event)
        return workers.outcomes
