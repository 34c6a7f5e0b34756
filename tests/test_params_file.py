"""The params file: QGC's .params format, strict reading, atomic writes, the coalescing saver,
run overrides, and a save killed with SIGKILL. No sockets here (see test_params_e2e.py)."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from vehicle.params import PARAMS, ParameterError, ParameterStore
from vehicle.params_file import (
    COLUMNS_HEADER,
    ParamsFile,
    ParamsFileError,
    format_params,
    open_store,
    parse_params,
    read_params_file,
    vehicle_params_path,
    write_atomic,
)
from vehicle.params_saver import ParamsSaver

REPO = Path(__file__).resolve().parents[1]
DEFAULTS = {p.name: p.default for p in PARAMS}

# What QGroundControl writes from its Parameters page (header, tabs, 18 decimals for floats).
QGC_SAVED = (
    "# Onboard parameters for Vehicle 1\n"
    "#\n"
    "# Stack: PX4 Pro\n"
    "# Vehicle: Multi-Rotor\n"
    "# Version: 1.15.0 \n"
    "# Git Revision: 0b4b6e6b4e000000\n"
    "#\n"
    "# Vehicle-Id Component-Id Name Value Type\n"
    "1\t1\tMIS_TAKEOFF_ALT\t7.500000000000000000\t9\n"
    "1\t1\tMPC_XY_P\t0.949999988079071045\t9\n"
    "1\t1\tSYS_AUTOSTART\t10016\t6\n"
)


# ---- the format ------------------------------------------------------------

def test_what_qgc_writes_is_read_and_names_we_lack_are_skipped_with_their_line():
    contents = parse_params(QGC_SAVED)
    assert contents.values == {"MIS_TAKEOFF_ALT": 7.5, "MPC_XY_P": 0.949999988079071045}
    assert contents.skipped == ("line 11: unknown parameter 'SYS_AUTOSTART'",)


def test_what_we_write_is_qgc_format_and_reads_back_exactly():
    values = dict(DEFAULTS, MIS_TAKEOFF_ALT=7.5, MPC_XY_P=0.949999988079071045, MQ_RP_POLE1=-0.01)
    text = format_params(values, sysid=42, compid=1)
    lines = text.splitlines()
    assert lines[0] == "# Onboard parameters for Vehicle 42"
    assert COLUMNS_HEADER in lines
    rows = [line.split("\t") for line in lines if not line.startswith("#")]
    assert len(rows) == len(PARAMS)
    assert all(len(r) == 5 and r[0] == "42" and r[1] == "1" and r[4] == "9" for r in rows)
    assert [r[2] for r in rows] == [p.name for p in PARAMS]        # the store's order: param_index
    assert parse_params(text).values == values                     # bit for bit


@pytest.mark.parametrize("row, reason", [
    ("1\t1\tMPC_TKO_SPEED\t1.5", "expected 5 tab-separated fields"),
    ("1 1 MPC_TKO_SPEED 7.5 9", "expected 5 tab-separated fields"),
    ("1\t1\tMPC_TKO_SPEED\tseven\t9", "not a number"),
    ("1\t1\tMPC_TKO_SPEED\tnan\t9", "must be finite"),
    ("1\t1\tMPC_TKO_SPEED\tinf\t9", "must be finite"),
    ("1\t1\tMPC_TKO_SPEED\t1000\t9", "outside [0.1, 5]"),
    ("1\t1\tMPC_TKO_SPEED\t1.5\t11", "MAV_PARAM_TYPE"),
    ("1\t1\tMPC_TKO_SPEED\t1.5\t6", "is an integer"),
    ("x\t1\tMPC_TKO_SPEED\t1.5\t9", "vehicle id"),
    ("1\t300\tMPC_TKO_SPEED\t1.5\t9", "component id"),
    ("1\t1\tMPC_XY_P\t1\t9", "given twice (first at line 10)"),
])
def test_a_malformed_row_is_refused_with_the_file_and_its_line(row, reason):
    text = QGC_SAVED.replace("1\t1\tSYS_AUTOSTART\t10016\t6\n", row + "\n")
    with pytest.raises(ParamsFileError) as info:
        parse_params(text, "vehicle.params")
    assert info.value.line == 11 and info.value.path == "vehicle.params"
    assert str(info.value).startswith("vehicle.params:11: ") and reason in str(info.value)


def test_a_file_that_is_not_text_is_refused_with_its_line(tmp_path):
    path = tmp_path / "v.params"
    path.write_bytes(b"# header\n1\t1\tMPC_XY_P\t1\t9\n\xff\xfe\n")
    with pytest.raises(ParamsFileError, match=r"v\.params:3: not UTF-8"):
        read_params_file(path)


def test_comments_and_blank_lines_only_mean_every_default(tmp_path):
    assert parse_params("# nothing\n\n#\n").values == {}


# ---- atomic writes and the file ----------------------------------------------

def test_a_missing_file_is_created_from_the_defaults_and_writes_leave_no_temporary(tmp_path):
    file = ParamsFile(tmp_path / "v.params", sysid=3)
    store, contents = open_store(file)
    assert contents.values == DEFAULTS and store.persisted() == DEFAULTS
    write_atomic(file.path, format_params(dict(DEFAULTS, MIS_TAKEOFF_ALT=9.0), sysid=3))
    assert read_params_file(file.path).values["MIS_TAKEOFF_ALT"] == 9.0
    assert sorted(os.listdir(tmp_path)) == ["v.params"]


def test_swarm_files_are_named_by_vehicle_id(tmp_path):
    assert vehicle_params_path(tmp_path, 7) == tmp_path / "vehicle-7.params"


# ---- run overrides and storage commands ------------------------------------

def test_a_run_override_is_live_but_storage_keeps_the_file_value_until_a_set():
    store = ParameterStore({"MIS_TAKEOFF_ALT": 9.0}, stored={"MIS_TAKEOFF_ALT": 4.0, "MPC_XY_P": 2.0})
    assert store.get("MIS_TAKEOFF_ALT") == 9.0 and store.get("MPC_XY_P") == 2.0
    assert store.persisted()["MIS_TAKEOFF_ALT"] == 4.0
    assert store.overridden() == {"MIS_TAKEOFF_ALT"}
    store.set("MIS_TAKEOFF_ALT", 6.0)                     # an accepted PARAM_SET is kept
    assert store.persisted()["MIS_TAKEOFF_ALT"] == 6.0 and not store.overridden()


def test_an_override_without_a_file_value_keeps_the_default():
    store = ParameterStore({"MPC_LAND_SPEED": 1.2})
    assert store.persisted()["MPC_LAND_SPEED"] == DEFAULTS["MPC_LAND_SPEED"]


def test_read_write_reset_against_a_file(tmp_path):
    file = ParamsFile(tmp_path / "v.params", sysid=1)
    store, _ = open_store(file, {"MPC_LAND_SPEED": 1.2})
    saver = ParamsSaver(interval_s=3600.0)            # nothing is written unless asked or closed
    saver.attach(store, file, written=True)
    try:
        file.write(dict(DEFAULTS, MIS_TAKEOFF_ALT=5.0))
        assert store.load_from_storage() == len(PARAMS)
        assert store.get("MIS_TAKEOFF_ALT") == 5.0
        assert store.get("MPC_LAND_SPEED") == DEFAULTS["MPC_LAND_SPEED"]   # the override ends on a read

        file.path.write_text("1\t1\tMIS_TAKEOFF_ALT\t6\t9\n1\t1\tMPC_XY_P\tbad\t9\n")
        with pytest.raises(ParamsFileError, match=":2: "):
            store.load_from_storage()
        assert store.get("MIS_TAKEOFF_ALT") == 5.0                          # nothing applied

        store.set("MPC_XY_P", 2.0)
        store.save_to_storage()
        saver.flush()
        assert read_params_file(file.path).values["MPC_XY_P"] == 2.0

        store.reset_to_defaults()
        assert store.values().raw == DEFAULTS
        saver.flush()
        assert read_params_file(file.path).values == DEFAULTS
    finally:
        saver.close()


def test_without_storage_read_and_write_say_why_and_reset_still_works():
    store = ParameterStore({"MPC_XY_P": 2.0})
    with pytest.raises(ParameterError, match="--params-file"):
        store.load_from_storage()
    with pytest.raises(ParameterError, match="--params-file"):
        store.save_to_storage()
    store.reset_to_defaults()
    assert store.get("MPC_XY_P") == DEFAULTS["MPC_XY_P"]


# ---- the saver ----------------------------------------------------------------

def test_a_burst_of_sets_to_many_vehicles_is_one_write_each_and_close_writes_the_last(tmp_path):
    saver = ParamsSaver(interval_s=3600.0)
    files, stores = [], []
    for i in range(20):
        file = ParamsFile(tmp_path / f"vehicle-{i + 1}.params", sysid=i + 1)
        store, _ = open_store(file)
        saver.attach(store, file, written=True)
        files.append(file)
        stores.append(store)
    for step in range(50):                      # a QGC bulk upload, many times over
        for store in stores:
            store.set("MIS_TAKEOFF_ALT", 1.0 + step)
            store.set("MPC_XY_P", 0.5 + step / 100)
    saver.close()
    assert saver.stats.saves == len(stores)
    for file in files:
        assert read_params_file(file.path).values["MIS_TAKEOFF_ALT"] == 50.0


def test_the_saver_thread_writes_after_its_interval_without_being_asked(tmp_path):
    file = ParamsFile(tmp_path / "v.params", sysid=1)
    store, _ = open_store(file)
    saver = ParamsSaver(interval_s=0.0)
    saver.attach(store, file, written=True)
    try:
        store.set("MIS_TAKEOFF_ALT", 8.0)
        done = False
        for _ in range(200_000):                # bounded; the thread needs a few ms
            if read_params_file(file.path).values.get("MIS_TAKEOFF_ALT") == 8.0:
                done = True
                break
            os.sched_yield()
        assert done
    finally:
        saver.close()


def test_a_set_that_changes_nothing_on_disk_is_not_written(tmp_path):
    file = ParamsFile(tmp_path / "v.params", sysid=1)
    store, _ = open_store(file, {"MIS_TAKEOFF_ALT": 9.0})
    saver = ParamsSaver(interval_s=3600.0)
    saver.attach(store, file, written=True)
    store.set("MPC_XY_P", DEFAULTS["MPC_XY_P"])
    saver.close()
    assert saver.stats.saves == 0


# ---- SIGKILL in the middle of saves -----------------------------------------

SAVING_CHILD = textwrap.dedent("""
    import sys
    from vehicle.params import PARAMS
    from vehicle.params_file import ParamsFile
    path, count = sys.argv[1], int(sys.argv[2])
    base = {p.name: p.default for p in PARAMS}
    file = ParamsFile(__import__("pathlib").Path(path), sysid=1)
    for i in range(count):
        file.write(dict(base, MIS_TAKEOFF_ALT=2.0 + i % 2, MQ_POS_MAX=1000.0 + i % 2))
        print(i, flush=True)
""")


@pytest.mark.parametrize("kill_after", [0, 1, 3, 7, 15, 31, 63, 127])
def test_a_save_killed_with_sigkill_leaves_the_old_or_the_new_file_never_garbage(tmp_path, kill_after):
    """The child saves in a tight, bounded loop; it spends nearly all its time inside
    write_atomic, so a SIGKILL sent after it reports ``kill_after`` saves lands in one."""
    path = tmp_path / "v.params"
    ParamsFile(path, sysid=1).write(DEFAULTS)
    child = subprocess.Popen([sys.executable, "-c", SAVING_CHILD, str(path), "100000"], cwd=REPO,
                             stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout is not None
        for _ in range(kill_after + 1):
            if not child.stdout.readline():
                break
        child.send_signal(signal.SIGKILL)
        assert child.wait(timeout=30) == -signal.SIGKILL
    finally:
        if child.poll() is None:
            child.kill()
            child.wait(timeout=30)
        child.stdout.close()
    values = read_params_file(path).values          # whole and well-formed, or this raises
    assert set(values) == set(DEFAULTS)
    assert values["MIS_TAKEOFF_ALT"] in (2.0, 3.0)
    assert values["MQ_POS_MAX"] == values["MIS_TAKEOFF_ALT"] + 998.0        # one save, never two halves
    store, _ = open_store(ParamsFile(path, sysid=1))                         # and a restart loads it
    assert math.isclose(store.get("MIS_TAKEOFF_ALT"), values["MIS_TAKEOFF_ALT"])
