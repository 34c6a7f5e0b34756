"""MAVProxy 1.8.75's `fence` and `rally` modules upload a geofence and rally points,
which come back equal over the mission protocol (a pymavlink ground station
downloads them; test_fence_e2e flies against such a fence).

MAVProxy runs as in test_mavproxy (stdin a pipe, state in tmp_path, udpout to
the vehicle's own GCS port). Its files are its own legacy formats: a fence is
a return point, the vertices and a closing point ("lat lon" lines); a rally file
has "RALLY lat lon alt break_alt land_dir flags" lines. Instance 605.
"""

from __future__ import annotations

import pytest
from pymavlink.dialects.v20 import common as M
from test_fence_e2e import FENCE_HALF_M, _lat_lon
from test_mavproxy import MAVPROXY, MavproxySession
from test_mission_e2e import Gcs

from gcs_bridge.mavlink.layout import addressing

pytestmark = pytest.mark.skipif(MAVPROXY is None, reason="MAVProxy is not installed (pip install -e '.[test]')")

CORNERS = [(FENCE_HALF_M, FENCE_HALF_M), (FENCE_HALF_M, -FENCE_HALF_M), (-FENCE_HALF_M, -FENCE_HALF_M),
           (-FENCE_HALF_M, FENCE_HALF_M)]
RALLY = [(25.0, 5.0), (-20.0, -5.0)]


def _near(m, lat: float, lon: float) -> bool:
    """Within a unit of degE7 of the file's 7-decimal value (MAVProxy truncates with int())."""
    return abs(m.x - round(float(f"{lat:.7f}") * 1e7)) <= 1 and abs(m.y - round(float(f"{lon:.7f}") * 1e7)) <= 1


def test_mavproxy_fence_and_rally_uploads(mavquad_vehicle, tmp_path):
    v = mavquad_vehicle(605, speed=5)
    a = addressing(v.instance)
    points = [_lat_lon(0.0, 0.0)] + [_lat_lon(n, e) for n, e in CORNERS] + [_lat_lon(*CORNERS[0])]
    (tmp_path / "fence.txt").write_text("".join(f"{lat:.7f} {lon:.7f}\n" for lat, lon in points))
    (tmp_path / "rally.txt").write_text("".join(f"RALLY {lat:.7f} {lon:.7f} 15 0 0 0\n"
                                                for lat, lon in (_lat_lon(n, e) for n, e in RALLY)))
    mp = MavproxySession(a.gcs_bind, a.sysid, tmp_path)
    gcs = None
    try:
        mp.expect(f"Detected vehicle {a.sysid}:1", 15)
        mp.send("module load fence")
        mp.expect("Loaded module fence", 10)
        mp.send("module load rally")
        mp.expect("Loaded module rally", 10)
        mp.send(f"fence load {tmp_path / 'fence.txt'}")
        mp.expect("Sent all 5 fence items", 20)
        mp.send(f"rally load {tmp_path / 'rally.txt'}")
        mp.expect("Sent all 2 rally items", 20)

        gcs = Gcs(a.gcs_bind, a.sysid)
        fence = gcs.download(M.MAV_MISSION_TYPE_FENCE)
        assert [m.command for m in fence] == [M.MAV_CMD_NAV_FENCE_RETURN_POINT] + \
            [M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION] * 4
        assert all(m.param1 == 4.0 for m in fence[1:])
        for m, (lat, lon) in zip(fence, points):
            assert _near(m, lat, lon)
        rally = gcs.download(M.MAV_MISSION_TYPE_RALLY)
        assert [m.command for m in rally] == [M.MAV_CMD_NAV_RALLY_POINT] * 2
        assert all(_near(m, *_lat_lon(n, e)) for m, (n, e) in zip(rally, RALLY))
    finally:
        if gcs is not None:
            gcs.close()
        mp.close()
