"""A Ray driver for the two-host test: run on the head's host, place echo workers
with SPREAD, reach each over the network, stop them, print one JSON line.

    python tests/two_host_ray_driver.py --address 10.213.0.1:6379 --node-ip 10.213.0.1 --nodes 2 --workers 2

Waits (bounded) for ``--nodes`` live nodes before placing, so SPREAD has every
node to choose from. The last line is ``{"ok": true|false, "nodes": [...],
"outcomes": [...], "answers": [...]}``.
"""

from __future__ import annotations

import argparse
import json
import socket
import sys
import time
from pathlib import Path

TESTS = Path(__file__).resolve().parent
sys.path.insert(0, str(TESTS))

import swarm_workers  # noqa: E402
from gcs_bridge.swarm.placement import REPORT, RayWorkers, connect_ray  # noqa: E402

WORKER_MAX_S = 60.0


def live_nodes(ray) -> list[str]:
    return sorted(n["NodeManagerAddress"] for n in ray.nodes() if n.get("Alive"))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--address", required=True, help="the Ray head, HOST:PORT")
    ap.add_argument("--node-ip", required=True, help="this host's address (the head's)")
    ap.add_argument("--nodes", type=int, default=2, help="live nodes to wait for before placing")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--strategy", default="SPREAD")
    ap.add_argument("--wall-s", type=float, default=60.0, help="bound on each wait")
    args = ap.parse_args()

    import ray

    result: dict = {"ok": False}
    with connect_ray(args.address, node_ip_address=args.node_ip, log_to_driver=False):
        end = time.monotonic() + args.wall_s
        nodes = live_nodes(ray)
        for _ in range(int(args.wall_s / 0.2) + 1):
            if len(nodes) >= args.nodes or time.monotonic() > end:
                break
            time.sleep(0.2)
            nodes = live_nodes(ray)
        result["nodes"] = nodes
        if len(nodes) < args.nodes:
            result["error"] = f"only {len(nodes)} live nodes after {args.wall_s:g} s"
            print(json.dumps(result), flush=True)
            return 1
        specs = [{"max_s": WORKER_MAX_S}] * args.workers
        with RayWorkers(swarm_workers.udp_echo, specs, import_paths=[str(TESTS)], strategy=args.strategy,
                        ready_timeout_s=args.wall_s) as workers:
            ports: dict[int, tuple[str, int]] = {}
            for ev in workers.events(args.wall_s):
                if ev["kind"] == REPORT and "udp" in ev["report"]:
                    ports[ev["worker"]] = tuple(ev["report"]["udp"])
                if len(ports) == args.workers:
                    break
            answers = []
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                s.settimeout(10)
                for i in sorted(ports):
                    s.sendto(f"hello {i}".encode(), ports[i])
                    data, peer = s.recvfrom(2048)
                    answers.append({"from": list(peer), **json.loads(data)})
            outcomes = workers.stop(grace_s=args.wall_s)
        result.update(ok=len(answers) == args.workers, answers=answers,
                      outcomes=[o.as_dict() for o in outcomes])
    print(json.dumps(result), flush=True)
    return 0 if result["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
