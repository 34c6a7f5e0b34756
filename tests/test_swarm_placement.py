"""Swarm placement on both backends: spawned processes, and Ray actors on a real
local Ray (started once for this module, on 127.0.0.1).

The worker (swarm_workers.udp_echo) binds a UDP socket on its node's address
and answers datagrams, so the test reaches every placed worker through the
network stack, not through the backend. Every wait is bounded; nothing is timed.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import tempfile
import time
from pathlib import Path

import pytest

import swarm_workers
from gcs_bridge.swarm.placement import (
    DIED, DONE, FAILED, KILLED, REPORT, STARTED, PlacementError, ProcessWorkers, RayWorkers, place_workers,
    run_workers, worker_ref,
)

TESTS = str(Path(__file__).resolve().parent)
START_S = 60.0          # until every worker has reported its port
END_S = 60.0            # until the workers told to fail have ended
WORKER_MAX_S = 60.0     # a worker's own bound on its life


def udp_ports(workers, expected: int, timeout_s: float = START_S) -> dict[int, tuple[str, int]]:
    """Follow the events until each worker has said where it listens."""
    ports: dict[int, tuple[str, int]] = {}
    for ev in workers.events(timeout_s):
        if ev["kind"] == REPORT and "udp" in ev["report"]:
            ports[ev["worker"]] = tuple(ev["report"]["udp"])
        if len(ports) == expected:
            break
    assert len(ports) == expected, [o.as_dict() for o in workers.outcomes]
    return ports


def ask(address: tuple[str, int], text: str) -> dict:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.settimeout(10)
        s.sendto(text.encode(), address)
        data, peer = s.recvfrom(2048)
    assert peer == address
    return json.loads(data)


def check_two_echo_workers(workers, node_ip: str) -> None:
    ports = udp_ports(workers, 2)
    answers = {i: ask(ports[i], f"hello {i}") for i in sorted(ports)}
    assert [answers[i]["worker"] for i in (0, 1)] == [0, 1]
    assert {a["echo"] for a in answers.values()} == {"hello 0", "hello 1"}
    pids = {a["pid"] for a in answers.values()}
    assert len(pids) == 2 and os.getpid() not in pids          # each worker is a process of its own
    outcomes = workers.stop(grace_s=30)
    for o in outcomes:
        assert o.status == DONE, o
        assert o.node_ip == node_ip and o.pid == answers[o.index]["pid"]
        assert o.result == {"answered": 1, "stopped": True}
        assert o.last_report == {"answered": 1} and o.reports == 2


# ---- the interface --------------------------------------------------------------------


def test_a_worker_must_be_importable_by_name():
    assert worker_ref(swarm_workers.udp_echo) == "swarm_workers:udp_echo"
    with pytest.raises(PlacementError, match="not importable"):
        worker_ref(lambda spec, emit, should_stop: {})
    with pytest.raises(PlacementError, match="cannot import"):
        ProcessWorkers("swarm_workers:no_such_function", [{}], import_paths=[TESTS])
    with pytest.raises(PlacementError, match="'placement' is the backend's"):
        ProcessWorkers(swarm_workers.udp_echo, [{"placement": 1}], import_paths=[TESTS])
    with pytest.raises(PlacementError, match="not plain JSON"):
        ProcessWorkers(swarm_workers.udp_echo, [{"x": object()}], import_paths=[TESTS])
    with pytest.raises(PlacementError, match="backend must be one of"):
        place_workers(swarm_workers.udp_echo, [{}], backend="ssh")


# ---- backend 1: processes ---------------------------------------------------------------


def test_two_process_workers_answer_on_their_own_sockets_and_stop_when_asked():
    with ProcessWorkers(swarm_workers.udp_echo, [{"max_s": WORKER_MAX_S}] * 2, import_paths=[TESTS]) as workers:
        assert workers.backend == "process" and len(workers) == 2
        check_two_echo_workers(workers, "127.0.0.1")


def test_process_workers_that_raise_die_or_ignore_stop_are_reported_and_the_call_returns():
    specs = [{"max_s": WORKER_MAX_S}, {"fail": "raise"}, {"fail": "kill"}, {"ignore_stop": True, "max_s": WORKER_MAX_S}]
    with ProcessWorkers(swarm_workers.udp_echo, specs, import_paths=[TESTS]) as workers:
        for _ in workers.events(END_S):
            if workers.outcomes[1].status and workers.outcomes[2].status:
                break
        failed, died = workers.outcomes[1], workers.outcomes[2]
        assert failed.status == FAILED and "RuntimeError: worker 1 was told to fail" in failed.error
        assert died.status == DIED and "killed by SIGKILL" in died.error and died.reports == 1
        outcomes = workers.stop(grace_s=1.0)
    assert [o.status for o in outcomes] == [DONE, FAILED, DIED, KILLED]
    assert outcomes[0].result["stopped"] is True


def test_run_workers_streams_every_event_and_returns_the_outcomes():
    events = []
    specs = [{"max_s": 0.3}, {"fail": "raise"}, {"ignore_stop": True, "max_s": WORKER_MAX_S}]
    # the timeout must outlast spawning three interpreters on a busy machine, so
    # that only the worker that ignores the stop is still running when it falls
    outcomes = run_workers(swarm_workers.udp_echo, specs, backend="process", timeout_s=6.0, stop_grace_s=0.5,
                           on_event=events.append, import_paths=[TESTS])
    assert [o.status for o in outcomes] == [DONE, FAILED, KILLED]
    assert outcomes[0].result == {"answered": 0, "stopped": False}
    for i, last in enumerate((DONE, FAILED, KILLED)):
        kinds = [ev["kind"] for ev in events if ev["worker"] == i]
        assert kinds == [STARTED, REPORT, last]


# ---- backend 2: Ray actors on a local Ray ----------------------------------------------------


@pytest.fixture(scope="module")
def local_ray():
    pytest.importorskip("ray", reason="the Ray backend needs the cluster extra: pip install -e '.[cluster]'")
    from gcs_bridge.swarm.placement import connect_ray

    temp_dir = tempfile.mkdtemp(prefix="mqray-")      # short: Ray's socket paths live under it
    try:
        with connect_ray("local", num_cpus=2, object_store_mb=80, temp_dir=temp_dir) as conn:
            yield conn
    finally:
        shutil.rmtree(temp_dir, ignore_errors=True)


def test_local_ray_is_on_loopback_with_the_cpus_asked_for(local_ray):
    import ray

    assert local_ray.local and local_ray.node_ip == "127.0.0.1"
    nodes = [n for n in ray.nodes() if n["Alive"]]
    assert [n["NodeManagerAddress"] for n in nodes] == ["127.0.0.1"]
    assert ray.cluster_resources()["CPU"] == 2


def test_two_ray_actors_answer_on_their_own_sockets_and_stop_when_asked(local_ray):
    with RayWorkers(swarm_workers.udp_echo, [{"max_s": WORKER_MAX_S}] * 2, import_paths=[TESTS]) as workers:
        assert workers.backend == "ray"
        check_two_echo_workers(workers, "127.0.0.1")


def test_ray_actors_that_raise_die_or_ignore_stop_are_reported_and_the_call_returns(local_ray):
    specs = [{"fail": "raise"}, {"fail": "kill"}, {"ignore_stop": True, "max_s": WORKER_MAX_S}]
    with RayWorkers(swarm_workers.udp_echo, specs, import_paths=[TESTS], cpus_per_worker=0.5) as workers:
        for _ in workers.events(END_S):
            if workers.outcomes[0].status and workers.outcomes[1].status:
                break
        failed, died = workers.outcomes[0], workers.outcomes[1]
        assert failed.status == FAILED and "RuntimeError: worker 0 was told to fail" in failed.error
        assert failed.node_ip == "127.0.0.1"
        # an actor's undelivered reports die with it; where it was is known before it runs
        assert died.status == DIED and "actor died" in died.error.lower()
        assert died.node_ip == "127.0.0.1" and died.pid not in (None, os.getpid())
        outcomes = workers.stop(grace_s=1.0)
    assert [o.status for o in outcomes] == [FAILED, DIED, KILLED]


def test_a_placement_the_cluster_cannot_hold_fails_within_its_timeout(local_ray):
    import ray

    with pytest.raises(PlacementError, match="no room for 2 workers"):
        RayWorkers(swarm_workers.udp_echo, [{}] * 2, import_paths=[TESTS], strategy="STRICT_SPREAD", ready_timeout_s=3)
    end = time.monotonic() + 30                           # Ray frees a removed group's CPUs by itself
    for _ in range(300):
        if ray.available_resources().get("CPU") == 2 or time.monotonic() > end:
            break
        time.sleep(0.1)
    assert ray.available_resources().get("CPU") == 2      # nothing left reserved
