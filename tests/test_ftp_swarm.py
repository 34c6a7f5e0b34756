"""Component metadata in a swarm: every vehicle of one process answers FTP on its
own ports with its own sessions, from one shared copy of the metadata bytes.
Real UDP sockets on loopback, simulated time (the runtime drives the clients'
script). Instances 45 and 46."""

from __future__ import annotations

import json
import lzma

from pymavlink.dialects.v20 import common as M

from gcs_bridge.mavlink.component_metadata import PARAMETERS_PATH, metadata_for
from gcs_bridge.mavlink.ftp import MAX_DATA_LEN, FtpError, FtpPayload, Opcode
from gcs_bridge.mavlink.layout import addressing
from vehicle.params import PARAMS
from vehicle.runtime import Runtime

from test_swarm_bridge import Clients, open_swarm, pack, udp

SWARM = (45, 46)


def ftp(sysid: int, payload: FtpPayload) -> bytes:
    return pack(M.MAVLink_file_transfer_protocol_message(0, sysid, 1, list(payload.encode())))


def test_each_vehicle_serves_the_shared_metadata_over_its_own_session():
    where = {i: addressing(i) for i in SWARM}
    sockets = {f"api{i}": udp(where[i].api_dest) for i in SWARM}
    path = PARAMETERS_PATH.encode()
    script = []
    for i in SWARM:
        sysid, port, name = where[i].sysid, where[i].api_bind, f"api{i}"
        script += [
            (0.5, name, ftp(sysid, FtpPayload(0, 0, Opcode.OPEN_FILE_RO, len(path), data=path)), port),
            (1.0, name, ftp(sysid, FtpPayload(1, 0, Opcode.BURST_READ_FILE, MAX_DATA_LEN)), port),
        ]
    # the first vehicle's session is still open: a second open there is refused, the other's is not affected
    script.append((1.5, f"api{SWARM[0]}", ftp(where[SWARM[0]].sysid, FtpPayload(40, 0, Opcode.OPEN_FILE_RO, len(path),
                                                                               data=path)), where[SWARM[0]].api_bind))
    clients = Clients(sockets, script)
    bridge, sim = open_swarm(SWARM)
    try:
        Runtime(sim, [bridge, clients], speed=None, duration_s=2.0).run()
        clients.drain()
        nodes = [e.node for e in bridge.endpoints]
        assert nodes[0].ftp.files is nodes[1].ftp.files is metadata_for(PARAMS).files
        for i in SWARM:
            replies = [(m.get_srcSystem(), m.target_system, FtpPayload.decode(m.payload))
                       for _src, m in clients.of(f"api{i}", "FILE_TRANSFER_PROTOCOL")]
            assert replies and {(s, t) for s, t, _ in replies} == {(where[i].sysid, 255)}
            payloads = [p for _, _, p in replies]
            assert payloads[0].opcode == Opcode.ACK and payloads[0].req_opcode == Opcode.OPEN_FILE_RO
            data = b"".join(p.data for p in payloads if p.req_opcode == Opcode.BURST_READ_FILE and p.opcode == Opcode.ACK)
            eof = [p for p in payloads if p.req_opcode == Opcode.BURST_READ_FILE and p.opcode == Opcode.NAK]
            assert len(eof) == 1 and eof[0].error == FtpError.EOF
            assert json.loads(lzma.decompress(data))["parameters"][0]["name"] == PARAMS[0].name
        again = [FtpPayload.decode(m.payload) for _s, m in clients.of(f"api{SWARM[0]}", "FILE_TRANSFER_PROTOCOL")][-1]
        assert again.seq == 41 and again.error == FtpError.NO_SESSIONS_AVAILABLE
    finally:
        bridge.close()
        clients.close()
