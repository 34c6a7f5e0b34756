"""MAVProxy 1.8.75's `wp load` of a QGC WPL 110 file and `wp list`, against `mavquad run`.

MAVProxy runs as in test_mavproxy (stdin a pipe, state in tmp_path, udpout to
the vehicle's own GCS port); its wp module is loaded at run time. Instance 604.
"""

from __future__ import annotations

import pytest
from test_mavproxy import MAVPROXY, MavproxySession

from gcs_bridge.mavlink.layout import addressing

pytestmark = pytest.mark.skipif(MAVPROXY is None, reason="MAVProxy is not installed (pip install -e '.[test]')")

# QGC WPL 110: seq current frame command p1 p2 p3 p4 lat lon alt autocontinue
PLAN = """QGC WPL 110
0\t1\t0\t16\t0\t0\t0\t0\t47.397742\t8.545594\t488.000000\t1
1\t0\t3\t22\t0\t0\t0\t0\t47.397742\t8.545594\t10.000000\t1
2\t0\t3\t16\t0\t0\t0\t0\t47.398500\t8.546000\t15.000000\t1
3\t0\t2\t206\t25\t0\t1\t0\t0\t0\t0\t1
4\t0\t3\t16\t0\t0\t0\t0\t47.398000\t8.547000\t15.000000\t1
5\t0\t2\t20\t0\t0\t0\t0\t0\t0\t0\t1
"""


INT_FRAME_AS_FLOAT = {5.0: 0.0, 6.0: 3.0}     # GLOBAL_INT, GLOBAL_RELATIVE_ALT_INT: same meaning


def rows(text: str) -> list[list[float]]:
    out = []
    for line in text.strip().splitlines()[1:]:
        f = [float(x) for x in line.split()]
        out.append(f[:2] + [INT_FRAME_AS_FLOAT.get(f[2], f[2])] + f[3:])
    return out


def test_mavproxy_wp_load_and_list(mavquad_vehicle, tmp_path):
    v = mavquad_vehicle(604, speed=5)
    a = addressing(v.instance)
    (tmp_path / "plan.txt").write_text(PLAN)
    mp = MavproxySession(a.gcs_bind, a.sysid, tmp_path)
    try:
        mp.expect(f"Detected vehicle {a.sysid}:1", 15)
        mp.send("module load wp")
        mp.expect("Loaded module wp", 10)
        mp.send(f"wp load {tmp_path / 'plan.txt'}")
        mp.expect("Sent all 6 waypoints", 20)
        mp.send("wp list")
        mp.expect("Requesting 6 waypoints", 10)
        line = mp.expect("Saved 6 waypoints to", 20)
        saved_path = line.split("Saved 6 waypoints to", 1)[1].strip()
        saved = (tmp_path / saved_path).read_text()     # relative to MAVProxy's cwd, or absolute
        got, sent = rows(saved), rows(PLAN)
        assert len(got) == len(sent)
        for g, s in zip(got, sent):
            assert g[2:8] == s[2:8] and g[11] == s[11]
            assert g[8] == pytest.approx(s[8], abs=1e-6) and g[9] == pytest.approx(s[9], abs=1e-6)
            assert g[10] == pytest.approx(s[10], abs=1e-3)
    finally:
        mp.close()


def flight_plan() -> str:
    """Takeoff, a waypoint, a camera trigger (stored, passed over), a waypoint, a land: frame 3
    (GLOBAL_RELATIVE_ALT) and 2 (MISSION), positions placed with the telemetry's own projection."""
    from gcs_bridge.mavlink.telemetry import TelemetryContext, lat_lon_from_ned
    ctx = TelemetryContext()

    def at(n: float, e: float) -> str:
        lat, lon = lat_lon_from_ned(ctx, n, e)
        return f"{lat:.7f}\t{lon:.7f}"
    return (f"QGC WPL 110\n"
            f"0\t1\t3\t22\t0\t0\t0\t0\t{at(0, 0)}\t6.000000\t1\n"
            f"1\t0\t3\t16\t0\t0\t0\t0\t{at(15, 0)}\t8.000000\t1\n"
            f"2\t0\t2\t206\t25\t0\t1\t0\t0\t0\t0\t1\n"
            f"3\t0\t3\t16\t0\t0\t0\t0\t{at(15, 15)}\t8.000000\t1\n"
            f"4\t0\t3\t21\t0\t0\t0\t0\t{at(0, 15)}\t0.000000\t1\n")


def test_mavproxy_wp_load_and_the_mission_flown(mavquad_vehicle, tmp_path):
    """Instance 645: `wp load`, arm, AUTO.MISSION by DO_SET_MODE (MAVProxy's `mode` word
    cannot build PX4's mode tuple), MISSION_CURRENT through every item, the landing."""
    v = mavquad_vehicle(645, speed=5)
    a = addressing(v.instance)
    (tmp_path / "flight.txt").write_text(flight_plan())
    mp = MavproxySession(a.gcs_bind, a.sysid, tmp_path)
    try:
        mp.expect(f"Detected vehicle {a.sysid}:1", 15)
        mp.send("module load wp")
        mp.expect("Loaded module wp", 10)
        mp.send(f"wp load {tmp_path / 'flight.txt'}")
        mp.expect("Sent all 5 waypoints", 20)
        mp.send("arm throttle")
        mp.expect("ARMED", 5)
        mp.send("long MAV_CMD_DO_SET_MODE 1 4 4")
        mp.expect("DO_SET_MODE: ACCEPTED", 5)
        mp.expect("Mode MISSION", 5)
        for seq in (1, 3, 4):                  # MAVProxy says each new current item (2 passes at once)
            mp.expect(f"waypoint {seq}", 60)
        mp.expect("Mission finished, landed", 60)
        mp.expect("DISARMED", 30)
    finally:
        mp.close()
