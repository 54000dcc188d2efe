"""fit_stem: DBH, statuses, determinism, edge cases, baselines, real-data acceptance."""

from __future__ import annotations

import csv

import numpy as np
import pytest

import macif
from conftest import shared_data
from macif import simulate
from macif.errors import InvalidInputError
from macif.stem import SECTION_COLUMNS, fit_stem


@pytest.fixture(scope="module")
def stem():
    return simulate.simulate_stem(rng=7, height_m=3.0, dbh_m=0.3, points_per_m2=3000)


@pytest.fixture(scope="module")
def branched(stem):
    return simulate.add_branches(stem.xyz, rng=8)


def test_clean_stem(stem):
    xyz = stem.xyz.copy()
    res = fit_stem(xyz, seed=0)
    np.testing.assert_array_equal(xyz, stem.xyz)  # input untouched
    assert res.dbh_status == "measured"
    assert abs(res.dbh_m - stem.dbh_m) < 0.005
    assert abs(res.x_m - stem.x_m) < 0.005 and abs(res.y_m - stem.y_m) < 0.005
    assert res.sections.columns == SECTION_COLUMNS
    assert res.version == macif.__version__ and res.params["window"] == 10
    assert res.taper_m_per_m < 0 and res.volume_m3 > 0
    ok = np.isin(res.sections["status"].astype(str), ("reference", "accepted", "corrected"))
    truth_d = np.interp(res.sections["z_m"][ok], stem.truth["z_m"], stem.truth["diameter_m"])
    assert np.abs(res.sections["diameter_m"][ok] - truth_d).mean() < 0.005


def test_branches_are_repaired(stem, branched):
    res = fit_stem(branched.xyz, seed=0, isolate="none")
    base = fit_stem(branched.xyz, "hyper_rlts", seed=0, isolate="none")
    assert abs(res.dbh_m - stem.dbh_m) < 0.01
    # HyperRLTS alone fits the 1.3 m branch; the evidence check refuses to report it
    assert abs(base.unchecked_dbh_m - stem.dbh_m) > 0.05
    assert base.dbh_status == "failed" and "rejected" in base.message
    assert "corrected" in res.status_counts() or "carried" in res.status_counts()


def test_isolation_keeps_the_stem_for_every_method(stem, branched):
    # with the stem isolated first, even the paper's plain baselines come close on the branched
    # stem (branch bases inside the annulus still pull a plain least-squares circle a little)
    for method, tol in (("macif", 0.01), ("lsq", 0.03)):
        res = fit_stem(branched.xyz, method, seed=0)
        paper = fit_stem(branched.xyz, method, seed=0, isolate="none")
        assert res.isolation is not None and res.isolation.found
        assert res.params["isolate"] == "auto"
        assert abs(res.dbh_m - stem.dbh_m) < tol, method
        assert abs(res.dbh_m - stem.dbh_m) <= abs(paper.unchecked_dbh_m - stem.dbh_m) + 0.002, method


def test_same_seed_same_result(branched):
    a = fit_stem(branched.xyz, seed=3).to_dict()
    b = fit_stem(branched.xyz, seed=3).to_dict()
    assert a == b


@pytest.mark.parametrize("method", ["lsq", "hyper_rlts", "hyper-rlts"])
def test_baselines_correct_nothing(stem, method):
    res = fit_stem(stem.xyz, method, seed=0)
    assert res.method == "hyper_rlts" if method.startswith("hyper") else res.method == method
    assert set(res.sections["status"]) <= {"fitted", "empty", "failed"}
    fitted = res.sections["status"] == "fitted"
    np.testing.assert_array_equal(res.sections["radius_m"][fitted], res.sections["initial_radius_m"][fitted])


def test_short_slice_empty_sections_and_gap(stem):
    z = stem.xyz[:, 2]
    piece = stem.xyz[(z > 1.1) & (z < 1.5) & ~((z > 1.36) & (z < 1.45))]
    res = fit_stem(piece, seed=0)
    assert not res.axis.aligned and np.isnan(res.lean_deg)
    assert res.status_counts().get("empty", 0) >= 1
    assert res.dbh_status == "measured" and abs(res.dbh_m - stem.dbh_m) < 0.01
    gap = stem.xyz[(z < 1.2) | (z > 1.4)]
    res = fit_stem(gap, seed=0)
    assert res.dbh_status == "interpolated" and abs(res.dbh_m - stem.dbh_m) < 0.01
    low = fit_stem(stem.xyz[z < 1.0], seed=0)
    assert low.dbh_status == "failed" and np.isnan(low.dbh_m) and "breast height" in low.message


def test_lean_is_measured_and_straightened():
    st = simulate.simulate_stem(rng=11, height_m=4.0, lean_deg=8.0, points_per_m2=2000)
    res = fit_stem(st.xyz, seed=0)
    assert res.axis.aligned and abs(res.lean_deg - 8.0) < 1.5
    assert abs(res.dbh_m - st.dbh_m) < 0.01


def test_bad_input():
    with pytest.raises(InvalidInputError):
        fit_stem(np.zeros((5, 2)))
    with pytest.raises(InvalidInputError, match="method"):
        fit_stem(np.zeros((5, 3)), "nope")
    with pytest.raises(InvalidInputError, match="seed"):
        fit_stem(np.zeros((5, 3)), seed=-1)


def test_pointcloud_frame_and_height_field(stem):
    cloud = macif.PointCloud(stem.xyz + np.array([0, 0, 50.0]), offset=[1000.0, 2000.0, 0.0],
                             attributes={"HeightAboveGround": stem.xyz[:, 2]})
    res = fit_stem(cloud, seed=0)
    assert abs(res.x_m - (1000.0 + stem.x_m)) < 0.005 and abs(res.y_m - (2000.0 + stem.y_m)) < 0.005
    assert abs(res.dbh_m - stem.dbh_m) < 0.005


def _read_pcd(path):
    raw = path.read_bytes()
    start = raw.index(b"DATA binary\n") + len(b"DATA binary\n")
    return np.frombuffer(raw[start:], dtype=np.float32).reshape(-1, 3).astype(np.float64)


@pytest.mark.slow
def test_pine_profile_acceptance():
    cloud = macif.read_cloud(shared_data("treels", "pine.laz"))
    res = fit_stem(cloud, seed=0)
    field = np.loadtxt(shared_data("treels", "pine_field_diameters.csv"), delimiter=",",
                       skiprows=1, usecols=(0, 1))
    z, d = res.sections["z_m"], res.sections["diameter_m"]
    for h, ref in field:
        est = d[np.argmin(np.abs(z - h))]
        tol = 0.01 if h == 1.3 else 0.02 if h <= 8 else 0.03 if h <= 12 else None
        if tol is not None:
            assert abs(est - ref) <= tol, (h, est, ref)
    assert abs(res.dbh_m - 0.253) <= 0.01


@pytest.mark.slow
def test_treescope_acceptance():
    with shared_data("treescope", "reference_dbh.csv").open() as f:
        rows = list(csv.DictReader(f))
    errors = []
    for row in rows:
        if row["note"]:
            continue
        res = fit_stem(_read_pcd(shared_data("treescope", row["file"])), seed=0)
        errors.append(100 * res.dbh_m - float(row["dbh_cm"]))
    assert len(errors) == 16
    assert np.sqrt(np.mean(np.square(errors))) <= 1.2
