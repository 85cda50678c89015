"""`offboard import-ulog`: real PX4 logs (a hardware flight, a PX4 v1.14 SITL flight; pyulog's test data, BSD
licence in tests/data/px4-ulog/) into recordings on the project's entity paths that `rerun rrd verify` accepts;
a truncated log and one without vehicle_local_position are one line and exit 2."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from pyulog import ULog
from rerun.chunk import RrdReader

from mavlink_bridge import frames
from offboard.logs.rrd import verify

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "tests" / "data" / "px4-ulog"
HARDWARE, SITL = DATA / "sample_log_small.ulg", DATA / "sample_px4_events.ulg"


def _import(log: Path, out: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "offboard.cli", "import-ulog", str(log), "-o", str(out)],
                          cwd=ROOT, capture_output=True, text=True, timeout=180)


def _rows(path: Path) -> dict[str, int]:
    rows: dict[str, int] = {}
    for chunk in RrdReader(path).store().stream().to_chunks():
        if not chunk.is_static:
            rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    return rows


def _scalars(path: Path, entity: str) -> tuple[np.ndarray, np.ndarray]:
    t, v = [], []
    for chunk in RrdReader(path).store().stream().to_chunks():
        if chunk.entity_path == "/" + entity and not chunk.is_static:
            rb = chunk.to_record_batch()
            t.append(rb.column("sim_time").cast(pa.int64()).to_numpy() / 1e9)
            v.append(np.array(rb.column("Scalars:scalars").to_pylist()))
    return np.concatenate(t), np.concatenate(v)


@pytest.mark.parametrize("log", [HARDWARE, SITL], ids=["hardware", "sitl"])
def test_a_real_px4_log_imports_into_a_recording_that_verifies(log, tmp_path):
    out = tmp_path / "px4.rrd"
    res = _import(log, out)
    assert res.returncode == 0, res.stderr
    assert res.stdout.startswith(f"import-ulog: {out} from {log.name}: ") and res.stderr == ""
    assert verify(out) is None
    assert [b.application_id for b in RrdReader(out).blueprints()] == ["mrise-offboard"]
    ulog = ULog(str(log), ["vehicle_local_position"])
    lp = ulog.get_dataset("vehicle_local_position").data
    t, p = _scalars(out, "estimate/position")
    np.testing.assert_allclose(t, (lp["timestamp"].astype(np.int64) - ulog.start_timestamp) / 1e6)
    np.testing.assert_allclose(p, frames.vec_ned_to_enu(np.column_stack([lp["x"], lp["y"], lp["z"]])), rtol=1e-6)
    rows = _rows(out)
    for entity in ("/estimate/velocity", "/estimate/quaternion", "/estimate/euler", "/estimate/body_rates",
                   "/world/estimate", "/world/flown_path", "/command/attitude_sp", "/command/rates_sp",
                   "/controller/phi_d", "/plant/events", "/link/statustext"):
        assert rows.get(entity, 0) > 0, entity


def test_the_sitl_log_brings_its_setpoints_and_names_what_it_lacks(tmp_path):
    res = _import(SITL, tmp_path / "sitl.rrd")
    assert res.returncode == 0, res.stderr
    assert "; not in the log: vehicle_local_position_groundtruth, vehicle_attitude_groundtruth" in res.stdout
    rows = _rows(tmp_path / "sitl.rrd")
    assert rows["/reference/position"] == rows["/world/desired"] > 100
    assert "/plant/position" not in rows                      # no ground truth in a PX4 log without a simulator's


def test_a_truncated_log_is_one_line_and_exit_2(tmp_path):
    cut = tmp_path / "cut.ulg"
    cut.write_bytes(SITL.read_bytes()[:800_000])
    res = _import(cut, tmp_path / "cut.rrd")
    assert res.returncode == 2 and res.stdout == ""
    assert res.stderr.count("\n") == 1 and "Traceback" not in res.stderr
    assert res.stderr.startswith(f"offboard: error: {cut}: truncated: a 'D' message at byte 799919 needs")
    assert "(the data after t = 15.004 s are missing)" in res.stderr
    assert not (tmp_path / "cut.rrd").exists()


def test_a_log_cut_in_its_definitions_is_one_line_and_exit_2(tmp_path):
    cut = tmp_path / "head.ulg"
    cut.write_bytes(SITL.read_bytes()[:1000])
    res = _import(cut, tmp_path / "head.rrd")
    assert res.returncode == 2 and res.stderr.count("\n") == 1
    assert res.stderr.startswith(f"offboard: error: {cut}: truncated: a 'F' message at byte 964")


def test_a_log_without_vehicle_local_position_is_one_line_and_exit_2(tmp_path):
    full = ULog(str(SITL))
    keep = [d.name for d in full.data_list if d.name != "vehicle_local_position"]
    thin = tmp_path / "thin.ulg"
    ULog(str(SITL), keep).write_ulog(str(thin))
    assert "vehicle_local_position" not in {d.name for d in ULog(str(thin)).data_list}
    res = _import(thin, tmp_path / "thin.rrd")
    assert res.returncode == 2 and res.stderr.count("\n") == 1 and "Traceback" not in res.stderr
    assert res.stderr.startswith(f"offboard: error: {thin}: topic vehicle_local_position missing (the log has ")


@pytest.mark.parametrize("content, message", [(b"not a log at all", "not a ULog file (no 'ULog' header)"),
                                              (None, "no such file")])
def test_not_a_log_is_one_line_and_exit_2(tmp_path, content, message):
    path = tmp_path / "x.ulg"
    if content is not None:
        path.write_bytes(content)
    res = _import(path, tmp_path / "x.rrd")
    assert res.returncode == 2 and res.stderr == f"offboard: error: {path}: {message}\n"
