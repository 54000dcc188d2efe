"""Hostile inputs: every read returns a finite cloud or raises a one-line MacifError.

The mutators and hand-made cases are those of benchmarks/fuzz_readers.py (its large run is in
benchmarks/README.md); here hypothesis drives them over small generated files, and each failure
class the readers were hardened against has its own test. LAZ inputs that could still reach
lazrs's allocator are read in child processes only.
"""

from __future__ import annotations

import argparse
import importlib.util
import random
import re
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from conftest import circle_points
from macif._validation import check_seed
from macif.errors import InvalidInputError, MacifError, UnsupportedFormatError
from macif.fit import METHODS, fit_circle
from macif.io import read_cloud
from macif.io._lasfile import check_las_structure

_SPEC = importlib.util.spec_from_file_location(
    "fuzz_readers", Path(__file__).resolve().parents[1] / "benchmarks" / "fuzz_readers.py")
assert _SPEC is not None and _SPEC.loader is not None
fuzz = importlib.util.module_from_spec(_SPEC)
sys.modules["fuzz_readers"] = fuzz
_SPEC.loader.exec_module(fuzz)

#: Bases hypothesis mutates in this process: every format but LAZ.
_IN_PROCESS = ("gen_ascii.ply", "gen_ble.ply", "gen_bbe.ply", "gen_ascii.pcd", "gen_binary.pcd",
               "gen_compressed.pcd", "gen_space.xyz", "gen_header.csv", "gen_cloudcompare.txt",
               "gen_plain.npy", "gen_structured.npy", "gen_fortran.npy", "gen_12_pf0.las",
               "gen_14_pf6_extra.las")


@pytest.fixture(scope="module")
def corpus(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("corpus")
    fuzz.write_corpus(folder, fuzz.synthetic_points(200, seed=1))
    return folder


@pytest.fixture(scope="module")
def bases(corpus: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in corpus.iterdir()}


@pytest.fixture(scope="module")
def cases(bases: dict[str, bytes]) -> dict[str, tuple[str, bytes, int]]:
    return fuzz.handmade_cases(bases)


def _assert_contract(path: Path) -> None:
    outcome, detail = fuzz.classify(path)
    assert outcome in ("read", "clean_error"), (outcome, detail)


def test_corpus_reads(corpus: Path) -> None:
    """Unmutated, every base file is a cloud (else the mutations would test little)."""
    for path in sorted(corpus.iterdir()):
        assert len(read_cloud(path)) == 200, path.name


@settings(max_examples=250, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(name=st.sampled_from(_IN_PROCESS), seed=st.integers(0, 2**32 - 1))
def test_mutated_inputs_keep_the_contract(
    name: str, seed: int, bases: dict[str, bytes], tmp_path: Path
) -> None:
    fmt = name.rsplit(".", 1)[1]
    path = tmp_path / f"mutated.{fmt}"
    path.write_bytes(fuzz.mutate(bases[name], fmt, random.Random(seed)))
    _assert_contract(path)


def test_mutated_laz_in_child_processes(corpus: Path) -> None:
    """The hand-made cases and 400 mutated inputs (a sixth of them LAZ) through the harness's
    children: an abort, a hang or a MemoryError there fails this test, not the test run."""
    results: dict[int, tuple[str, str]] = {}
    args = argparse.Namespace(seed=5, timeout=60.0)
    n = len(fuzz.Cases(corpus, 5).handmade) + 400
    fuzz._run_batch(list(range(n)), args, corpus, results)
    bad = {i: r for i, r in results.items() if r[0] not in ("read", "clean_error")}
    assert len(results) == n and not bad


# --------------------------------------------------------------------------------------------
# One test per failure class


@pytest.mark.parametrize(("name", "pattern"), [
    ("laz_chunk_table_68GB", r"chunk table claims 4294967295 chunks"),
    ("laz_chunk_table_3GB", r"chunk table claims 268435455 chunks"),
    ("laz_chunk_table_offset_past_end", r"chunk table offset 1099511627776 lies outside"),
    ("laz_chunk_size_0", r"chunk size 0"),
    ("laz_vlr_count_hang", r"declares 4294967295 VLRs"),
    ("laz_layer_size_4GB", r"chunk 1 claims layers of 42949\d+ bytes in \d+ bytes"),
])
def test_laz_rejected_before_lazrs(
    name: str, pattern: str, cases: dict[str, tuple[str, bytes, int]], tmp_path: Path
) -> None:
    """Corrupt LAZ chunk tables, layers and VLRs (lazrs aborted allocating 3-68 GB) are refused
    by the structure check, which reads the file's bytes and builds no decompressor (it calls
    lazrs's chunk-table reader only once the table's entry count fits the file)."""
    path = tmp_path / f"{name}.laz"
    path.write_bytes(cases[name][1])
    with pytest.raises(InvalidInputError, match=pattern):
        check_las_structure(path)


def test_laz_chunk_entries_checked(bases: dict[str, bytes], tmp_path: Path) -> None:
    """A chunk size beyond 256 MiB of points (lazrs allocated 88 GB for 2**31 - 1) is refused."""
    laz = bases["gen_14_pf7_extra.laz"]
    body = fuzz._vlr_body(laz, b"laszip encoded", 22204)
    path = tmp_path / "big_chunks.laz"
    path.write_bytes(fuzz._put_int(laz, body + 12, 4, 2**31 - 1))
    with pytest.raises(InvalidInputError, match=r"a chunk of 2147483647 points of \d+ bytes"):
        check_las_structure(path)


@pytest.mark.parametrize(("name", "error", "pattern"), [
    ("las_vlr_count_hang", InvalidInputError, r"declares 4294967295 VLRs, VLR \d+ starts past"),
    ("las_evlr_count_hang", InvalidInputError, r"EVLR \d+ of 4294967295 runs past"),
    ("las_creation_date_overflow", InvalidInputError, r"LAS/LAZ \(date value out of range\)"),
    ("las_point_offset_4GB", InvalidInputError, r"point-data offset 4294967295 do not fit"),
    ("las_zero_sized_extra_dim", InvalidInputError, r"extra dimension 1 has data type 0 with "
                                                    r"size 0"),
    ("las_scale_0", InvalidInputError, r"coordinate scale \[0\.0, 0\.001, 0\.001\] holds 0"),
    ("las_extra_dim_scale_0", InvalidInputError, r"extra dimension 1 has scale 0\.0"),
    ("las_point_count_huge", InvalidInputError, r"4294967295 points of 20 bytes declared"),
    ("las14_point_count_huge", InvalidInputError, r"9223372036854775808 points of \d+ bytes"),
    ("npy_token_error", InvalidInputError, r"corrupt or unreadable \.npy header"),
    ("npy_shape_2e40", InvalidInputError, r"declares shape \(1099511627776, 3\)"),
    ("npy_negative_shape", InvalidInputError, r"npy header"),
    ("npy_object", InvalidInputError, r"objects and empty records are refused"),
    ("npy_subarray_x", UnsupportedFormatError, r"field 'x' of dtype \('<f8', \(2,\)\)"),
    ("npy_string_field", UnsupportedFormatError, r"field 'name' of dtype \|S4"),
    ("npy_void_field", UnsupportedFormatError, r"field 'raw' of dtype \|V4"),
    ("npy_2d_structured", InvalidInputError, r"structured array of shape \(5, 2\)"),
    ("ply_duplicate_x", InvalidInputError, r"properties \['x', 'y', 'z', 'x'\]"),
    ("ply_negative_count", InvalidInputError, r"'vertex' has count -3"),
    ("ply_vertex_count_minus_1", InvalidInputError, r"'vertex' has count -1"),
    ("ply_element_before_vertex_minus_5", InvalidInputError, r"'face' has count -5"),
    ("pcd_ascii_hash_rows", InvalidInputError, r"truncated PCD: 2 of 3 points"),
    ("pcd_count_3_on_x", InvalidInputError, r"x, y, z must be numbers with COUNT 1"),
    ("pcd_points_minus_1", InvalidInputError, r"declares -1 points"),
    ("pcd_duplicate_field", InvalidInputError, r"names must be unique"),
    ("pcd_lzf_bomb", InvalidInputError, r"binary_compressed claims 1200000000 bytes from 8"),
    ("xyz_sparse_4GiB", InvalidInputError, r"NUL bytes where text is expected"),
    ("xyz_long_line", InvalidInputError, r"a line longer than 1048576 bytes"),
    ("csv_sparse_4GiB", InvalidInputError, r"NUL bytes where text is expected"),
    ("ply_ascii_sparse_4GiB", InvalidInputError, r"NUL bytes where text is expected"),
    ("pcd_ascii_sparse_4GiB", InvalidInputError, r"NUL bytes where text is expected"),
])
def test_failure_class_is_a_clean_error(
    name: str, error: type[MacifError], pattern: str,
    cases: dict[str, tuple[str, bytes, int]], tmp_path: Path,
) -> None:
    suffix, data, sparse = cases[name]
    path = tmp_path / f"{name}{suffix}"
    fuzz.write_input(path, data, sparse)
    with pytest.raises(error, match=pattern) as info:
        read_cloud(path)
    message = str(info.value)
    assert "\n" not in message and message.startswith(str(path))


def test_sparse_binary_pcd_reads_only_its_points(
    cases: dict[str, tuple[str, bytes, int]], tmp_path: Path
) -> None:
    """A 4 GiB file whose header declares 1000 points: 1000 points, not 4 GiB, are read."""
    suffix, data, sparse = cases["pcd_binary_sparse_4GiB"]
    path = tmp_path / f"sparse{suffix}"
    fuzz.write_input(path, data, sparse)
    assert read_cloud(path).xyz.shape == (1000, 3)


def test_ascii_pcd_hash_rows_are_comments(tmp_path: Path) -> None:
    path = tmp_path / "comments.pcd"
    path.write_text("VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
                    "POINTS 2\nDATA ascii\n1 2 3\n# 4 5 6\n#\n7 8 9\n")
    assert read_cloud(path).xyz.tolist() == [[1, 2, 3], [7, 8, 9]]


def test_laz_chunk_table_abort_case_in_a_child(cases: dict[str, tuple[str, bytes, int]],
                                               corpus: Path) -> None:
    """The 68 GB chunk table read end to end, in a child capped at 3 GB: a clean error."""
    ids = [i for i, (name, _) in enumerate(fuzz.Cases(corpus, 0).handmade)
           if name.startswith(("laz_chunk_table", "laz_layer"))]
    results: dict[int, tuple[str, str]] = {}
    fuzz._run_batch(ids, argparse.Namespace(seed=0, timeout=60.0), corpus, results)
    assert {r[0] for r in results.values()} == {"clean_error"} and len(results) == len(ids)


# --------------------------------------------------------------------------------------------
# Fits


@pytest.mark.parametrize("method", METHODS)
def test_fits_refuse_coordinates_that_overflow(method: str) -> None:
    """3DFin's fit raised scipy's overflow ValueError at 1e200 m; every method refuses it."""
    xy = circle_points(60) * 1e200
    with pytest.raises(InvalidInputError, match=re.escape("beyond the 1e+12 m")):
        fit_circle(xy, method, seed=0)


@pytest.mark.parametrize("method", METHODS)
def test_fits_at_the_coordinate_limit(method: str) -> None:
    """Just inside the limit no method raises (numpy warnings are errors here)."""
    fit = fit_circle(circle_points(60) + 9e11, method, seed=0)
    assert fit.method


@pytest.mark.parametrize("seed", [-1, True, 1.5, "7"])
def test_bad_seed_is_a_clean_error(seed: object) -> None:
    for method in METHODS:
        with pytest.raises(InvalidInputError, match=r"seed must be an integer >= 0"):
            fit_circle(circle_points(30), method, seed=seed)  # type: ignore[arg-type]


@pytest.mark.parametrize("seed", [-1, True, 2.0, "3"])
def test_check_seed_refuses(seed: object) -> None:
    with pytest.raises(InvalidInputError, match=r"seed must be an integer >= 0 or None"):
        check_seed(seed)


def test_numpy_integer_seed_is_accepted() -> None:
    assert check_seed(np.uint8(5)) == 5 and check_seed(None) is None
    a = fit_circle(circle_points(40, sigma_m=0.01), "rht", seed=np.int64(3))
    b = fit_circle(circle_points(40, sigma_m=0.01), "rht", seed=3)
    assert a.radius_m == b.radius_m


def test_a_full_disk_while_compressing_a_laz_is_said_as_such(tmp_path, monkeypatch):
    """lazrs reports a failed write of its output as ``LazrsError('Failed to call write')``;
    the write's own OSError (here ENOSPC) is what comes out, and its one line says what to do."""
    import errno
    import io as stdio

    from macif.cloud import PointCloud
    from macif.errors import error_line
    from macif.io import _las, write_cloud

    class FullDisk(stdio.FileIO):
        writes = 0

        def write(self, data):
            FullDisk.writes += 1
            if FullDisk.writes > 3:  # the header is written, then the disk is full
                raise OSError(errno.ENOSPC, "No space left on device")
            return super().write(data)

    class Sink(_las._WriteSink, FullDisk):
        pass

    monkeypatch.setattr(_las, "_WriteSink", Sink)
    rng = np.random.default_rng(0)
    cloud = PointCloud.from_xyz(rng.uniform(0, 10, (200_000, 3)))
    with pytest.raises(OSError) as raised:
        write_cloud(cloud, tmp_path / "full.laz")
    assert raised.value.errno == errno.ENOSPC and FullDisk.writes > 3
    assert error_line(raised.value).startswith("no space left on the output folder's device")
    assert not list(tmp_path.iterdir())  # no half-written file left


@pytest.mark.parametrize("shift_m", [0.0, 5e5])
def test_32_bit_coordinates_far_from_their_origin_are_refused(tmp_path, shift_m):
    """A PLY of float32 UTM coordinates steps by 3 cm (x) to 50 cm (y): refused, with the fix;
    the same stem in local float32 coordinates is read."""
    rng = np.random.default_rng(0)
    t = rng.uniform(0, 2 * np.pi, 2000)
    xyz = np.c_[shift_m + 0.15 * np.cos(t), 9 * shift_m + 0.15 * np.sin(t), rng.uniform(0, 3, 2000)]
    header = (
        "ply\nformat binary_little_endian 1.0\nelement vertex 2000\n"
        "property float x\nproperty float y\nproperty float z\nend_header\n"
    )
    path = tmp_path / "stem.ply"
    path.write_bytes(header.encode() + xyz.astype("<f4").tobytes())
    if shift_m:
        with pytest.raises(InvalidInputError, match=r"x is stored as 32-bit floats up to 500000 m, "
                           r"which step by 3\.1 cm: .*export the coordinates as doubles"):  # fmt: skip
            read_cloud(path)
    else:
        np.testing.assert_allclose(read_cloud(path).xyz, xyz.astype(np.float32), atol=1e-4)


def test_ascii_coordinates_keep_their_digits_whatever_float_size_the_header_declares(tmp_path):
    """An ascii PLY or PCD that declares 32-bit floats holds its values as text: a UTM easting
    is read to the mm, not rounded to a float32 (3 cm there) and then refused."""
    rows = "".join(f"{500000.1234 + i * 0.001:.4f} 4500000.5678 600.25\n" for i in range(50))
    ply = tmp_path / "utm.ply"
    ply.write_text(
        "ply\nformat ascii 1.0\nelement vertex 50\nproperty float x\nproperty float y\n"
        "property float z\nend_header\n" + rows
    )
    pcd = tmp_path / "utm.pcd"
    pcd.write_text(
        "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 50\nHEIGHT 1\n"
        "VIEWPOINT 0 0 0 1 0 0 0\nPOINTS 50\nDATA ascii\n" + rows
    )
    for path in (ply, pcd):
        cloud = read_cloud(path)
        xyz = np.asarray(cloud.xyz) + cloud.offset
        np.testing.assert_allclose(xyz[:, 0], 500000.1234 + np.arange(50) * 0.001, atol=1e-6)
        np.testing.assert_allclose(xyz[:, 1], 4500000.5678, atol=1e-6)


@pytest.mark.parametrize(("scale_m", "refused"), [(0.001, False), (0.02, False), (0.05, True)])
def test_a_las_scale_too_coarse_for_a_stem_is_refused(tmp_path, scale_m, refused):
    """LAS coordinates are integers times the header's scale: 5 cm steps cannot give a DBH (the
    TreeLS pine re-quantised so had none), 2 cm steps still can."""
    import laspy

    header = laspy.LasHeader(version="1.4", point_format=6)
    header.scales, header.offsets = [scale_m] * 3, [0.0, 0.0, 0.0]
    las = laspy.LasData(header)
    rng = np.random.default_rng(0)
    las.x, las.y, las.z = rng.uniform(0, 1, (3, 500))
    path = tmp_path / "coarse.laz"
    las.write(path)
    if refused:
        with pytest.raises(InvalidInputError, match=r"x is stored as integers of scale 0\.05 m, "
                           r"which step by 5\.0 cm: .*finer scale"):  # fmt: skip
            read_cloud(path)
    else:
        assert len(read_cloud(path)) == 500

