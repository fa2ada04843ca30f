"""The measurement table (DESIGN §7): exact CSV/Parquet round trips, validation messages.

Row convention under test: spreadsheet numbering, the header is row 1, the first data
row is row 2.
"""

from __future__ import annotations

import math
import os

import numpy as np
import pandas as pd
import pytest

import stiffbayes as sb
from stiffbayes.data import table as data
from stiffbayes.data.schema import joint_columns
from stiffbayes.errors import ConfigurationError, DataError
from stiffbayes.mechanics import sensors
from stiffbayes.mechanics.loads import THESIS_LOAD, ForcePull, load_to_dict


@pytest.fixture(scope="module")
def robot():
    return sb.load_robot("ur5")


@pytest.fixture(scope="module")
def dataset(robot):
    rng = np.random.default_rng(7)
    e = 5
    q = rng.uniform(-3.0, 3.0, (e, 6))
    # awkward floats: values that a %.6g or float32 writer would not round-trip
    q[0, 0] = 0.1 + 0.2
    q[1, 1] = np.nextafter(1.0, 2.0)
    w = rng.normal(size=(e, 6)) * 17.0
    sens = {
        "tracker": sensors.PointTracker([0.1, 0.0, 0.05], 2e-5),
        "wire": sensors.WirePotentiometer([0.5, 0.5, 0.0], [0.0, 0.0, 0.0], None),
        "enc": sensors.JointEncoders(6, 1e-6),
    }
    tracker = rng.normal(size=(e, 3)) * 1e-4
    tracker[2, 1] = np.nan  # a reading not taken: no row
    readings = {"tracker": tracker, "wire": rng.normal(size=(e, 1)) * 1e-4, "enc": rng.normal(size=(e, 6)) * 1e-5}
    return data.make_dataset(
        robot,
        sens,
        q,
        w,
        readings,
        sigma={"tracker": 2e-5, "enc": rng.uniform(1e-7, 1e-6, (e, 6))},
        experiment_ids=[3, 10, 11, 20, 21],
        loads={"thesis": THESIS_LOAD, "pull": ForcePull(50.0, [1.0, 0.0, 0.0], [0.0, 0.0, 0.1])},
        prior={"k0": [1e5, 1e5, 5e4, 1e4, 1e4, 1e4], "log_sd": 1.5, "sigma": {"wire": {"median": 1e-5}}},
    )


def _same(a: pd.DataFrame, b: pd.DataFrame) -> None:
    assert list(a.columns) == list(b.columns)
    assert len(a) == len(b)
    for c in a.columns:
        x, y = a[c].to_numpy(), b[c].to_numpy()
        if c in ("sensor",):
            assert list(x) == list(y), c
            continue
        assert x.dtype == y.dtype, c
        if x.dtype.kind == "f":
            nan_x, nan_y = np.isnan(x), np.isnan(y)
            assert np.array_equal(nan_x, nan_y), c
            assert np.all(x[~nan_x] == y[~nan_y]), c  # bit-exact, not allclose
        else:
            assert np.all(x == y), c


@pytest.mark.parametrize("suffix", [".csv", ".parquet"])
def test_round_trip_is_exact(tmp_path, dataset, suffix):
    path = tmp_path / f"data{suffix}"
    table, side = data.write_table(dataset, path)
    assert table == path and side == tmp_path / "data.toml" and side.exists()
    back = data.read_table(path)
    _same(dataset.frame, back.frame)
    m0, m1 = dataset.meta, back.meta
    assert m1.robot_ref == "ur5" and m1.source == side
    assert list(m1.sensors) == list(m0.sensors)
    for name in m0.sensors:
        assert sensors.sensor_to_dict(m1.sensors[name]) == sensors.sensor_to_dict(m0.sensors[name])
    assert {k: load_to_dict(v) for k, v in m1.loads.items()} == {k: load_to_dict(v) for k, v in m0.loads.items()}
    assert m1.prior == m0.prior
    # a second round trip of what was read gives the same bytes (CSV) / values
    path2 = tmp_path / "again" / f"data{suffix}"
    path2.parent.mkdir()
    data.write_table(back, path2)
    _same(back.frame, data.read_table(path2).frame)
    if suffix == ".csv":
        assert path.read_text() == path2.read_text()


def test_arrays(dataset):
    arr = dataset.arrays()
    f = dataset.frame
    assert arr.sensor_names == ("tracker", "wire", "enc")
    ids = dataset.experiment_ids()
    assert ids.tolist() == [3, 10, 11, 20, 21]
    assert arr.q.shape == (5, 6) and arr.wrench.shape == (5, 6)
    m = len(f)
    assert m == 5 * 3 - 1 + 5 + 5 * 6
    for name in ("experiment", "sensor", "component", "value", "sigma"):
        assert getattr(arr, name).shape == (m,)
    # every reading points at its experiment's pose and at its sensor
    np.testing.assert_array_equal(ids[arr.experiment], f["experiment"].to_numpy())
    np.testing.assert_array_equal(arr.q[arr.experiment], f[list(joint_columns(6))].to_numpy())
    np.testing.assert_array_equal(np.array(arr.sensor_names)[arr.sensor], f["sensor"].to_numpy())
    wire = arr.sensor == 1
    assert np.all(np.isnan(arr.sigma[wire])) and np.all(arr.sigma[arr.sensor == 0] == 2e-5)


def _write_csv(tmp_path, dataset, mutate=None, name="data.csv"):
    path = tmp_path / name
    data.write_table(dataset, path)
    if mutate is not None:
        frame = pd.read_csv(path, dtype=str, keep_default_na=False)
        frame = mutate(frame)
        frame.to_csv(path, index=False)
    return path


def _set(col, row, value):
    def f(frame):
        frame.loc[row, col] = value
        return frame

    return f


def _rename(old, new):
    return lambda frame: frame.rename(columns={old: new})


def _drop(col):
    return lambda frame: frame.drop(columns=[col])


CASES = {
    # name: (mutation, expected row, expected column, a word of the message)
    "missing column": (_drop("value"), 1, "value", "missing column"),
    "NaN value": (_set("value", 4, "nan"), 6, "value", "not a finite"),
    "inf joint": (_set("q3_rad", 0, "inf"), 2, "q3_rad", "not a finite"),
    "empty cell": (_set("fz_N", 2, ""), 4, "fz_N", "empty"),
    "text in number": (_set("mx_Nm", 3, "abc"), 5, "mx_Nm", "cannot parse"),
    "wrong joint count": (_drop("q6_rad"), 1, "q5_rad", "robot has 6 joints"),
    "unknown sensor": (_set("sensor", 5, "trakcer"), 7, "sensor", "unknown sensor 'trakcer'"),
    "component out of range": (_set("component", 1, "3"), 3, "component", "out of range"),
    "negative sigma": (_set("sigma", 8, "-1e-5"), 10, "sigma", "sigma must be > 0"),
    "force in kN": (_rename("fx_N", "fx_kN"), 1, "fx_kN", "wrench columns must be in N and Nm (fx_N"),
    "moment in Nmm": (_rename("mx_Nm", "mx_Nmm"), 1, "mx_Nmm", "wrench columns must be in N and Nm (fx_N"),
    "joint in deg": (_rename("q2_rad", "q2_deg"), 1, "q2_deg", "must be in rad"),
    "non-integer experiment": (_set("experiment", 6, "1.5"), 8, "experiment", "expected an integer"),
    "non-integer component": (_set("component", 2, "x"), 4, "component", "expected an integer"),
    "inconsistent pose": (_set("q2_rad", 1, "0.125"), 3, "q2_rad", "same pose and wrench"),
    "inconsistent wrench": (_set("fy_N", 2, "1.0"), 4, "fy_N", "same pose and wrench"),
    "unknown column": (lambda f: f.assign(notes="x"), 1, "notes", "unknown column"),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_malformed_tables_are_refused_with_file_row_column(tmp_path, dataset, case):
    mutate, row, col, words = CASES[case]
    path = _write_csv(tmp_path, dataset, mutate)
    with pytest.raises(DataError) as info:
        data.read_table(path)
    msg = str(info.value)
    assert "\n" not in msg
    assert str(path) in msg
    assert f"row {row} " in msg
    assert f"column {col!r}" in msg
    assert words in msg


def test_malformed_parquet_names_the_row(tmp_path, dataset):
    path = tmp_path / "data.parquet"
    data.write_table(dataset, path)
    frame = pd.read_parquet(path)
    frame.loc[9, "value"] = np.inf
    frame.to_parquet(path, index=False)
    with pytest.raises(DataError, match=r"data\.parquet, row 11 \(header is row 1\), column 'value'"):
        data.read_table(path)


def test_sidecar_problems(tmp_path, dataset):
    path = _write_csv(tmp_path, dataset)
    side = tmp_path / "data.toml"
    text = side.read_text()
    side.write_text(text.replace('robot = "ur5"', 'robot = "ur55"'))
    with pytest.raises(DataError, match=r"data\.toml: key 'robot': 'ur55' is neither a built-in robot"):
        data.read_table(path)
    side.write_text(text.replace("log_sd = 1.5", "log_sd = -1.0"))
    with pytest.raises(DataError, match=r"\[prior\]: key 'log_sd' must be > 0"):
        data.read_table(path)
    side.write_text(text.replace("k0 = [100000.0, 100000.0, 50000.0, 10000.0, 10000.0, 10000.0]", "k0 = [1.0, 2.0]"))
    with pytest.raises(DataError, match=r"\[prior\]: key 'k0' has 2 entries, the robot has 6 joints"):
        data.read_table(path)
    side.unlink()
    with pytest.raises(DataError, match=r"data\.toml: sidecar file not found"):
        data.read_table(path)


def test_robot_path_relative_to_the_sidecar(tmp_path, robot):
    from importlib import resources

    src = resources.files("stiffbayes.kinematics.robots") / "ur5.toml"
    (tmp_path / "robots").mkdir()
    mine = tmp_path / "robots" / "myarm.toml"
    mine.write_text(src.read_text().replace('name = "ur5"', 'name = "myarm"'))
    sens = {"enc": sensors.JointEncoders(6, 1e-6)}
    ds = data.make_dataset(str(mine), sens, np.zeros((1, 6)), np.ones((1, 6)), {"enc": np.full((1, 6), 1e-5)})
    out = tmp_path / "campaign" / "data.csv"
    out.parent.mkdir()
    data.write_table(ds, out)
    side_text = (out.parent / "data.toml").read_text()
    assert 'robot = "../robots/myarm.toml"' in side_text
    back = data.read_table(out)
    assert back.meta.robot.name == "myarm"


def test_write_is_atomic(tmp_path, dataset, monkeypatch):
    path = _write_csv(tmp_path, dataset)
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    # an invalid dataset is refused before anything is touched
    bad = data.Dataset(frame=dataset.frame.assign(value=np.nan), meta=dataset.meta)
    with pytest.raises(DataError, match="column 'value'"):
        data.write_table(bad, path)
    # a failure after the temporary files exist (an unreadable sidecar) leaves the old
    # files and no temporary file
    monkeypatch.setattr(data, "_toml_dumps", lambda doc: "robot = \n[[[")
    with pytest.raises(ValueError):
        data.write_table(dataset, path)
    after = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    assert after == before


def test_write_failure_mid_way_leaves_nothing(tmp_path, dataset, monkeypatch):
    real_replace = os.replace
    calls = []

    def failing_replace(a, b):
        calls.append(b)
        raise OSError(5, "Input/output error")

    monkeypatch.setattr(data.os, "replace", failing_replace)
    with pytest.raises(DataError, match="cannot write"):
        data.write_table(dataset, tmp_path / "data.parquet")
    monkeypatch.setattr(data.os, "replace", real_replace)
    assert calls and list(tmp_path.iterdir()) == []


def test_make_dataset_refuses_bad_arrays(robot):
    sens = {"tracker": sensors.PointTracker([0.0, 0.0, 0.0], 1e-5)}
    q, w = np.zeros((2, 6)), np.zeros((2, 6))
    with pytest.raises(ConfigurationError, match=r"readings\['tracker'\].*\(2, 3\)"):
        data.make_dataset(robot, sens, q, w, {"tracker": np.zeros((2, 2))})
    with pytest.raises(ConfigurationError, match="unknown sensor 'laser'"):
        data.make_dataset(robot, sens, q, w, {"laser": np.zeros((2, 3))})
    with pytest.raises(ConfigurationError, match=r"argument 'q'"):
        data.make_dataset(robot, sens, np.zeros((2, 5)), w, {"tracker": np.zeros((2, 3))})
    with pytest.raises(ConfigurationError, match=r"row 2 .*column 'value'"):
        data.make_dataset(robot, sens, q, w, {"tracker": np.array([[np.inf, 0, 0], [0, 0, 0]])})
    not_builtin = robot.replace(name="custom")
    with pytest.raises(ConfigurationError, match="robot_ref"):
        data.make_dataset(not_builtin, sens, q, w, {"tracker": np.zeros((2, 3))})
    tool = np.eye(4)
    tool[2, 3] = 0.1
    with pytest.raises(ConfigurationError, match="differs from the built-in 'ur5'"):
        data.make_dataset(robot.with_tool(tool), sens, q, w, {"tracker": np.zeros((2, 3))})


def test_float_text_is_shortest_repr(tmp_path, dataset):
    path = _write_csv(tmp_path, dataset)
    first = path.read_text().splitlines()[1].split(",")
    q1 = float(first[1])
    assert first[1] == repr(q1) and q1 == 0.1 + 0.2 and not math.isclose(q1, 0.3, rel_tol=0, abs_tol=0)

