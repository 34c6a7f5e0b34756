"""Worker functions for the placement tests (importable by name, as the swarm's are).

``udp_echo`` binds a UDP socket on its worker's node address and answers each
datagram with who it is, so a client can reach every placed worker over the
network. Bounded: it ends after ``max_s`` seconds or ``max_answers`` datagrams,
or when asked to stop (unless ``spec["ignore_stop"]``). ``spec["fail"]`` makes it fail after its first report:
``"raise"`` raises, ``"kill"`` SIGKILLs its own process (a crash without a word).
"""

from __future__ import annotations

import json
import os
import signal
import socket
import time

RECV_TIMEOUT_S = 0.1


def udp_echo(spec: dict, emit, should_stop) -> dict:
    where = spec["placement"]
    host = spec.get("host") or where["node_ip"]
    answered = 0
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind((host, 0))
        sock.settimeout(RECV_TIMEOUT_S)
        emit({"udp": [host, sock.getsockname()[1]], "pid": os.getpid()})
        if spec.get("fail") == "raise":
            raise RuntimeError(f"worker {where['index']} was told to fail")
        if spec.get("fail") == "kill":
            os.kill(os.getpid(), signal.SIGKILL)
        end = time.monotonic() + float(spec.get("max_s", 60.0))
        max_answers = int(spec.get("max_answers", 100))
        heed_stop = not spec.get("ignore_stop", False)
        for _ in range(int(float(spec.get("max_s", 60.0)) / RECV_TIMEOUT_S) + max_answers + 1):
            if answered >= max_answers or time.monotonic() >= end or (heed_stop and should_stop()):
                break
            try:
                data, peer = sock.recvfrom(2048)
            except socket.timeout:
                continue
            reply = {"worker": where["index"], "node_ip": where["node_ip"], "pid": os.getpid(),
                     "echo": data.decode("utf-8", "replace")}
            sock.sendto(json.dumps(reply).encode(), peer)
            answered += 1
            emit({"answered": answered})
    return {"answered": answered, "stopped": should_stop()}
