"""The paper's scenario (phi = theta = 0.5 rad, rates 0.5 rad/s, z = 1 m) on every plant."""

import csv
import math
import subprocess
import sys

import pytest

from vehicle.airframe import DEFAULT_AIRFRAME as AF
from vehicle.paper import CSV_COLUMNS, run_paper
from vehicle.plant import PlantModel

COL = {n: i for i, n in enumerate(CSV_COLUMNS)}


@pytest.fixture(scope="module")
def full_rows():
    return run_paper(PlantModel.FULL, sample_every=1)


def test_attitude_settles_within_two_percent_by_three_seconds(full_rows):
    late = [r for r in full_rows if r[0] >= 3.0]
    assert max(abs(r[COL["roll"]]) for r in late) < 0.02 * 0.5
    assert max(abs(r[COL["pitch"]]) for r in late) < 0.02 * 0.5


def test_altitude_holds_within_5cm_with_motor_dynamics(full_rows):
    assert max(abs(r[COL["z"]] - 1.0) for r in full_rows) < 0.05


def test_altitude_holds_within_1mm_with_ideal_actuators():
    rows = run_paper(PlantModel.IDEAL_ACTUATORS, sample_every=1)
    assert max(abs(r[COL["z"]] - 1.0) for r in rows) < 1e-3


def test_no_nan_and_motors_within_limits(full_rows):
    w_max = AF.rotor_speed_max_radps
    for r in full_rows:
        assert all(math.isfinite(x) for x in r)
        for i in range(1, 5):
            assert 0.0 <= r[COL[f"omega{i}"]] <= w_max * (1 + 1e-9)


def test_reduced_model_settles_too():
    rows = run_paper(PlantModel.REDUCED)
    late = [r for r in rows if r[0] >= 3.0]
    assert max(max(abs(r[COL["roll"]]), abs(r[COL["pitch"]])) for r in late) < 0.01


def test_paper_command_writes_csv_and_png(tmp_path):
    out = tmp_path / "o"
    res = subprocess.run([sys.executable, "-m", "gcs_bridge.cli", "paper", "--out", str(out)],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert f"wrote {out / 'paper.csv'}" in res.stdout
    with (out / "paper.csv").open() as f:
        rows = list(csv.reader(f))
    assert set("t,roll,pitch,yaw,z,vx,vy,vz,u1,u2,u3,u4".split(",")) <= set(rows[0])
    assert float(rows[-1][0]) == pytest.approx(6.0)
    png = out / "paper.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("flags", [["--model", "reduced"], ["--ideal-actuators"]])
def test_paper_command_switches_the_plant(tmp_path, flags):
    res = subprocess.run([sys.executable, "-m", "gcs_bridge.cli", "paper", "--out", str(tmp_path), *flags],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert ("model: reduced" if "reduced" in flags else "model: ideal") in res.stdout


def test_paper_command_without_matplotlib_still_writes_the_csv(tmp_path):
    # a matplotlib that cannot be imported, as on a machine without the plot extra
    blocker = tmp_path / "block"
    blocker.mkdir()
    (blocker / "matplotlib.py").write_text("raise ImportError('matplotlib is not installed')\n")
    env = {"PYTHONPATH": str(blocker)}
    import os
    env = {**os.environ, **env}
    res = subprocess.run([sys.executable, "-m", "gcs_bridge.cli", "paper", "--out", str(tmp_path / "o")],
                         capture_output=True, text=True, timeout=120, env=env)
    assert res.returncode == 0, res.stderr
    assert (tmp_path / "o" / "paper.csv").exists()
    assert not (tmp_path / "o" / "paper.png").exists()
    assert "pip install -e '.[plot]'" in res.stdout
