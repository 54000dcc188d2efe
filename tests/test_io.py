"""macif.io: every format from tiny generated files, round trips, windows, errors, real data."""

from __future__ import annotations

import csv
import struct

import laspy
import numpy as np
import pytest
from laspy.vlrs.known import GeoKeyDirectoryVlr, GeoKeyEntryStruct, WktCoordinateSystemVlr
from numpy.testing import assert_allclose, assert_array_equal

import macif
from conftest import shared_data
from macif import InvalidInputError, PointCloud, UnsupportedFormatError
from macif.io import crs_is_geographic, read_bounds, read_cloud, write_cloud
from macif.io._crs import crs_length_unit, geokey_directory
from macif.io._pcd import lzf_decompress

UTM = np.array([512_345.678, 5_123_456.789, 312.5])
WKT_UTM33 = (
    'PROJCS["WGS 84 / UTM zone 33N",GEOGCS["WGS 84",DATUM["WGS_1984",'
    'SPHEROID["WGS 84",6378137,298.257223563]],PRIMEM["Greenwich",0],'
    'UNIT["degree",0.0174532925199433]],PROJECTION["Transverse_Mercator"],'
    'UNIT["metre",1],AUTHORITY["EPSG","32633"]]'
)


def utm_points(n: int = 50, seed: int = 0) -> np.ndarray:
    """File-frame points near UTM coordinates, on a 1 mm grid."""
    rng = np.random.default_rng(seed)
    return np.round(UTM + rng.uniform(0, [20, 20, 15], (n, 3)), 3)


def make_las(path, xyz, *, version="1.4", point_format=6, extra=None, vlrs=(), scale=0.001):
    """A LAS/LAZ written with laspy directly (independent of macif's writer)."""
    header = laspy.LasHeader(version=version, point_format=point_format)
    header.scales = np.full(3, scale)
    header.offsets = np.floor(xyz.min(axis=0)) if len(xyz) else np.zeros(3)
    for name, values in (extra or {}).items():
        header.add_extra_dim(laspy.ExtraBytesParams(name=name, type=values.dtype))
    header.vlrs.extend(vlrs)
    las = laspy.LasData(header)
    las.x, las.y, las.z = xyz.T
    las.intensity = np.arange(len(xyz)) % 1000
    las.classification = np.arange(len(xyz)) % 3
    for name, values in (extra or {}).items():
        las[name] = values
    las.write(path)
    return path


def file_xyz(cloud: PointCloud) -> np.ndarray:
    return cloud.xyz + cloud.offset


# --- LAS / LAZ -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("version", "point_format", "suffix"),
    [("1.2", 0, ".las"), ("1.2", 1, ".las"), ("1.2", 3, ".laz"), ("1.4", 6, ".las"),
     ("1.4", 7, ".laz"), ("1.4", 8, ".las")],
)
def test_las_point_formats(tmp_path, version, point_format, suffix):
    xyz = utm_points()
    tree = np.arange(50, dtype=np.int32) // 10
    z0 = np.linspace(0, 15, 50).astype(np.float32)
    path = make_las(tmp_path / f"pf{point_format}{suffix}", xyz, version=version,
                    point_format=point_format, extra={"treeID": tree, "Z0": z0})
    cloud = read_cloud(path)
    assert cloud.xyz.dtype == np.float64 and cloud.offset[2] == 0
    assert_array_equal(cloud.offset, [*np.floor(xyz[:, :2].min(axis=0)), 0.0])
    assert_allclose(file_xyz(cloud), xyz, rtol=0, atol=1e-6)
    assert_array_equal(cloud.scale, [0.001] * 3)
    assert cloud.las_header.point_format.id == point_format
    standard = set(laspy.PointFormat(point_format).dimension_names) - {"X", "Y", "Z"}
    assert standard | {"treeID", "Z0"} == set(cloud.attributes)
    assert_array_equal(cloud.attributes["intensity"], np.arange(50))
    assert_array_equal(cloud.attributes["classification"], np.arange(50) % 3)
    assert cloud.tree_id_field == "treeID" and cloud.height_field == "Z0"
    assert_array_equal(cloud.attributes["treeID"], tree)
    assert cloud.attributes["Z0"].dtype == np.float32
    assert_array_equal(cloud.attributes["Z0"], z0)


def test_las_keeps_mm_precision_far_from_origin(tmp_path):
    xyz = np.array([[6_500_000.001, 4_400_000.002, 0.003], [6_500_000.999, 4_400_000.998, 1.0],
                    [6_500_100.0, 4_400_050.0, 30.0]])
    cloud = read_cloud(make_las(tmp_path / "far.las", xyz))
    assert_array_equal(cloud.offset, [6_500_000.0, 4_400_000.0, 0.0])
    assert_allclose(cloud.xyz[:2], [[0.001, 0.002, 0.003], [0.999, 0.998, 1.0]], atol=1e-9)


def test_las_crs_from_wkt_vlr_and_geokeys(tmp_path):
    xyz = utm_points(5)
    wkt = read_cloud(make_las(tmp_path / "wkt.las", xyz, vlrs=[WktCoordinateSystemVlr(WKT_UTM33)]))
    assert wkt.crs_wkt == WKT_UTM33
    geokeys = GeoKeyDirectoryVlr()
    key = GeoKeyEntryStruct()
    key.id, key.tiff_tag_location, key.count, key.value_offset = 3072, 0, 1, 32633
    geokeys.geo_keys = [key]
    geokeys.geo_keys_header.number_of_keys = 1
    old = read_cloud(make_las(tmp_path / "geo.las", xyz, version="1.2", point_format=1,
                              vlrs=[geokeys]))
    assert old.crs_wkt == "EPSG:32633"
    assert read_cloud(make_las(tmp_path / "none.las", xyz)).crs_wkt is None


def test_las_round_trip_keeps_header_frame_attributes_and_crs(tmp_path):
    xyz = utm_points()
    src = make_las(tmp_path / "in.laz", xyz, version="1.2", point_format=3,
                   extra={"treeID": np.arange(50, dtype=np.uint16)})
    cloud = read_cloud(src).with_attributes(crs_flag=np.arange(50) % 2 == 0)
    cloud = PointCloud(cloud.xyz, offset=cloud.offset, attributes=cloud.attributes,
                       scale=cloud.scale, crs_wkt=WKT_UTM33, las_header=cloud.las_header)
    write_cloud(cloud, tmp_path / "out.laz", attributes={"Intensity": np.full(50, 7)})
    back = read_cloud(tmp_path / "out.laz")
    assert_allclose(file_xyz(back), xyz, atol=1e-6)
    header = back.las_header
    assert header.version == "1.4" and header.point_format.id == 3
    assert_array_equal(header.offsets, np.floor(xyz.min(axis=0)))
    assert_array_equal(header.scales, [0.001] * 3)
    assert back.crs_wkt == WKT_UTM33 and header.global_encoding.wkt
    assert_array_equal(back.attributes["intensity"], 7)  # standard dim matched by name
    assert back.attributes["treeID"].dtype == np.uint16
    assert_array_equal(back.attributes["treeID"], np.arange(50))
    assert back.attributes["crs_flag"].dtype == np.uint8  # bool as uint8
    assert_array_equal(back.attributes["red"], cloud.attributes["red"])


def test_las_write_without_header_uses_pf6_mm_and_data_minimum(tmp_path):
    xyz = utm_points()
    tree = np.arange(50) // 5
    cloud = PointCloud.from_xyz(xyz, attributes={"treeID": tree, "HeightAboveGround": xyz[:, 2]})
    write_cloud(cloud, tmp_path / "new.las")
    with laspy.open(tmp_path / "new.las") as reader:
        header = reader.header
    assert header.point_format.id == 6 and header.version == "1.4"
    assert_array_equal(header.scales, [0.001] * 3)
    assert_array_equal(header.offsets, np.floor(xyz.min(axis=0)))
    back = read_cloud(tmp_path / "new.las")
    assert_allclose(file_xyz(back), xyz, atol=5e-4)
    assert back.height_field == "HeightAboveGround"
    assert_array_equal(back.attributes["treeID"], tree)
    assert back.crs_wkt is None and not back.las_header.global_encoding.wkt


def test_las_write_refuses_values_a_standard_field_would_wrap(tmp_path):
    cloud = PointCloud(np.zeros((3, 3)))
    for name, values in [("classification", [1, 2, 300]), ("Intensity", [1.5, 2, 3])]:
        with pytest.raises(InvalidInputError, match=f"{name}.*not integers") as err:
            write_cloud(cloud, tmp_path / "bad.las", attributes={name: np.array(values)})
        assert "bad.las" in str(err.value)
    assert not list(tmp_path.iterdir())  # atomic: nothing half-written is left behind
    write_cloud(cloud, tmp_path / "ok.las", attributes={"classification": np.array([1.0, 2, 3])})
    assert_array_equal(read_cloud(tmp_path / "ok.las").attributes["classification"], [1, 2, 3])


@pytest.mark.parametrize("crs", ["EPSG:32633", "EPSG:4326"])
def test_epsg_crs_without_a_header_is_written_as_geokeys(tmp_path, crs):
    write_cloud(PointCloud.from_xyz(utm_points(5), crs_wkt=crs), tmp_path / "epsg.laz")
    back = read_cloud(tmp_path / "epsg.laz")
    assert back.crs_wkt == crs
    assert crs_is_geographic(back.crs_wkt) == (crs == "EPSG:4326")


def test_write_never_mutates_the_cloud_or_the_attributes(tmp_path):
    xyz = utm_points()
    cloud = PointCloud.from_xyz(xyz, crs_wkt=WKT_UTM33)
    extra = {"flag": np.ones(50, dtype=bool)}
    before_xyz, before_offset = cloud.xyz.copy(), cloud.offset.copy()
    for suffix in (".las", ".ply", ".npy", ".csv"):
        write_cloud(cloud, tmp_path / f"a{suffix}", attributes=extra)
    assert_array_equal(cloud.xyz, before_xyz)
    assert_array_equal(cloud.offset, before_offset)
    assert extra["flag"].dtype == bool and dict(cloud.attributes) == {}
    assert read_cloud(tmp_path / "a.las").crs_wkt == WKT_UTM33
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.csv", "a.las", "a.npy", "a.ply"]


@pytest.mark.parametrize("suffix", [".las", ".laz", ".ply", ".npy", ".csv", ".xyz", ".txt"])
def test_round_trip_every_writer(tmp_path, suffix):
    xyz = utm_points()
    attrs = {"treeID": (np.arange(50) // 10).astype(np.int32),
             "Z0": np.linspace(0, 15, 50).astype(np.float32)}
    cloud = PointCloud.from_xyz(xyz, attributes=attrs)
    write_cloud(cloud, tmp_path / f"rt{suffix}")
    back = read_cloud(tmp_path / f"rt{suffix}")
    assert_allclose(file_xyz(back), xyz, rtol=0, atol=5e-4)
    assert_array_equal(back.offset, cloud.offset)
    assert back.tree_id_field == "treeID" and back.height_field == "Z0"
    assert_array_equal(back.attributes["treeID"], attrs["treeID"])
    assert_allclose(back.attributes["Z0"], attrs["Z0"], rtol=1e-7)



def test_laz_compressed_on_one_thread_is_the_same_file(tmp_path):
    """``parallel=False`` (lazrs's single-threaded compressor) writes the points the parallel
    compressor writes: the two files read back identically."""
    xyz = utm_points()
    cloud = PointCloud.from_xyz(xyz, attributes={"treeID": (np.arange(50) // 10).astype(np.int32)})
    write_cloud(cloud, tmp_path / "parallel.laz")
    write_cloud(cloud, tmp_path / "one.laz", parallel=False)
    a, b = laspy.read(tmp_path / "parallel.laz"), laspy.read(tmp_path / "one.laz")
    assert b.header.are_points_compressed
    assert_array_equal(a.points.array, b.points.array)

# --- PLY, PCD, text, NPY ---------------------------------------------------------------------

PLY_POINTS = np.array([[1.5, 2.5, 0.5], [-1.0, 3.25, 1.0], [0.0, 0.0, 2.0]])


def ply_bytes(fmt: str) -> bytes:
    header = (f"ply\nformat {fmt} 1.0\ncomment tiny\nelement vertex 3\nproperty float x\n"
              "property float y\nproperty double z\nproperty uchar intensity\n"
              "element face 1\nproperty list uchar int vertex_indices\nend_header\n")
    if fmt == "ascii":
        rows = "".join(f"{x} {y} {z} {i}\n" for i, (x, y, z) in enumerate(PLY_POINTS, start=10))
        return (header + rows + "3 0 1 2\n").encode()
    order = "<" if fmt == "binary_little_endian" else ">"
    vertex = np.empty(3, dtype=[("x", order + "f4"), ("y", order + "f4"), ("z", order + "f8"),
                                ("intensity", "u1")])
    vertex["x"], vertex["y"], vertex["z"] = PLY_POINTS.T
    vertex["intensity"] = [10, 11, 12]
    face = struct.pack(order + "B3i", 3, 0, 1, 2)
    return header.encode() + vertex.tobytes() + face


@pytest.mark.parametrize("fmt", ["ascii", "binary_little_endian", "binary_big_endian"])
def test_ply_formats(tmp_path, fmt):
    path = tmp_path / "tiny.PLY"
    path.write_bytes(ply_bytes(fmt))
    cloud = read_cloud(path)
    assert_array_equal(cloud.xyz, PLY_POINTS)
    assert_array_equal(cloud.offset, 0)
    assert list(cloud.attributes) == ["intensity"]
    assert_array_equal(cloud.attributes["intensity"], [10, 11, 12])


def pcd_bytes(kind: str, n: int = 4) -> bytes:
    xyz = np.arange(n * 3, dtype=np.float32).reshape(n, 3) / 4
    label = np.arange(n, dtype=np.uint32) + 100
    header = (f"# .PCD v0.7\nVERSION 0.7\nFIELDS x y z label\nSIZE 4 4 4 4\nTYPE F F F U\n"
              f"COUNT 1 1 1 1\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\n"
              f"DATA {kind}\n").encode()
    if kind == "ascii":
        return header + "".join(f"{a} {b} {c} {d}\n" for (a, b, c), d in zip(xyz, label)).encode()
    records = np.empty(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("label", "<u4")])
    records["x"], records["y"], records["z"] = xyz.T
    records["label"] = label
    if kind == "binary":
        return header + records.tobytes()
    plain = b"".join(records[name].tobytes() for name in records.dtype.names)  # field by field
    lzf = b"".join(bytes([len(plain[i:i + 32]) - 1]) + plain[i:i + 32]  # literal runs only
                   for i in range(0, len(plain), 32))
    return header + struct.pack("<II", len(lzf), len(plain)) + lzf


@pytest.mark.parametrize("kind", ["ascii", "binary", "binary_compressed"])
def test_pcd_formats(tmp_path, kind):
    path = tmp_path / "slice.pcd"
    path.write_bytes(pcd_bytes(kind))
    cloud = read_cloud(path)
    assert_array_equal(cloud.xyz, np.arange(12).reshape(4, 3) / 4)
    assert_array_equal(cloud.attributes["label"], [100, 101, 102, 103])


def test_lzf_back_references():
    assert lzf_decompress(bytes([2]) + b"abc" + bytes([0xE0, 2, 2]), 14) == b"abcabcabcabcab"
    with pytest.raises(ValueError, match="expected"):
        lzf_decompress(bytes([2]) + b"abc", 4)


@pytest.mark.parametrize(
    ("name", "text"),
    [("header.csv", "treeID,X,Y,Z,Z0\n3,500001.5,4000002.25,1.25,1.2\n4,500003,4000001,1.5,1.4\n"
                    "4,500002,4000003,1.75,1.7\n"),
     ("cc.txt", "//treeID;X;Y;Z;Z0\n3;500001.5;4000002.25;1.25;1.2\n4;500003;4000001;1.5;1.4\n"
                "4;500002;4000003;1.75;1.7\n"),
     ("tabs.xyz", "# comment\ntreeID\tx\ty\tz\tZ0\n3\t500001.5\t4000002.25\t1.25\t1.2\n"
                  "4\t500003\t4000001\t1.5\t1.4\n4\t500002\t4000003\t1.75\t1.7\n")],
)
def test_text_with_header_finds_columns_by_name(tmp_path, name, text):
    path = tmp_path / name
    path.write_text(text)
    cloud = read_cloud(path)
    assert_array_equal(cloud.offset, [500001.0, 4000001.0, 0.0])
    assert_allclose(file_xyz(cloud), [[500001.5, 4000002.25, 1.25], [500003, 4000001, 1.5],
                                      [500002, 4000003, 1.75]], atol=1e-9)
    assert cloud.tree_id_field == "treeID" and cloud.height_field == "Z0"
    assert cloud.attributes["treeID"].dtype == np.int64
    assert_array_equal(cloud.attributes["treeID"], [3, 4, 4])
    assert_allclose(cloud.attributes["Z0"], [1.2, 1.4, 1.7])


@pytest.mark.parametrize(("name", "sep"), [("plain.csv", ","), ("plain.xyz", " "),
                                           ("plain.txt", "\t")])
def test_text_without_header_is_x_y_z_then_columns(tmp_path, name, sep):
    path = tmp_path / name
    path.write_text("\n".join(sep.join(map(str, row)) for row in
                              [[0.1, 0.2, 1.3, 5.5], [0.4, -0.5, 1.4, 6.5], [1, 1, 1, 7]]) + "\n")
    cloud = read_cloud(path)
    assert_allclose(cloud.xyz, [[0.1, 0.2, 1.3], [0.4, -0.5, 1.4], [1, 1, 1]])
    assert list(cloud.attributes) == ["column_3"]
    assert_allclose(cloud.attributes["column_3"], [5.5, 6.5, 7])


def test_npy_plain_and_structured(tmp_path):
    plain = np.c_[utm_points(6), np.arange(6)]
    np.save(tmp_path / "plain.npy", plain)
    cloud = read_cloud(tmp_path / "plain.npy")
    assert_allclose(file_xyz(cloud), plain[:, :3], atol=1e-9)
    assert_array_equal(cloud.attributes["column_3"], np.arange(6))
    rec = np.zeros(6, dtype=[("X", "f8"), ("Y", "f8"), ("Z", "f4"), ("tree_id", "i4"),
                             ("normal", "f4", (3,))])
    rec["X"], rec["Y"], rec["Z"] = plain[:, 0], plain[:, 1], 1.5
    rec["tree_id"] = 9
    rec["normal"][:, 2] = 1
    np.save(tmp_path / "rec.data", rec)
    cloud = read_cloud(tmp_path / "rec.data.npy")
    assert_allclose(file_xyz(cloud)[:, :2], plain[:, :2], atol=1e-9)
    assert cloud.tree_id_field == "tree_id"
    assert_array_equal(cloud.attributes["normal_2"], 1)
    assert set(cloud.attributes) == {"tree_id", "normal_0", "normal_1", "normal_2"}


def test_format_argument_overrides_the_suffix(tmp_path):
    path = tmp_path / "points.dat"
    path.write_text("1 2 3\n4 5 6\n7 8 9\n")
    assert len(read_cloud(path, format="XYZ")) == 3
    assert len(read_cloud(path, format=".txt")) == 3


# --- windows -------------------------------------------------------------------------------


def grid_points() -> np.ndarray:
    """A 1 m grid of 20 x 20 points at UTM coordinates, heights 0..399 mm."""
    gx, gy = np.meshgrid(np.arange(20.0), np.arange(20.0))
    return np.c_[UTM[0] + gx.ravel(), UTM[1] + gy.ravel(), np.arange(400) / 1000]


@pytest.mark.parametrize("suffix", [".laz", ".csv"])
def test_bounds_and_buffer_return_exactly_the_window(tmp_path, suffix):
    xyz = grid_points()
    path = tmp_path / f"plot{suffix}"
    if suffix == ".laz":
        make_las(path, xyz)
    else:
        write_cloud(PointCloud.from_xyz(xyz), path)
    full = read_cloud(path)
    bounds = (UTM[0] + 3.5, UTM[1] + 10.5, UTM[0] + 8.5, UTM[1] + 14.5)
    inside = ((xyz[:, 0] > bounds[0] - 1) & (xyz[:, 0] < bounds[2] + 1)
              & (xyz[:, 1] > bounds[1] - 1) & (xyz[:, 1] < bounds[3] + 1))
    for chunk_size in (7, 2_000_000):
        win = read_cloud(path, bounds=bounds, buffer_m=0.75, chunk_size=chunk_size)
        assert len(win) == 7 * 6
        assert_array_equal(win.offset, full.offset)  # one frame for every window of a file
        assert_allclose(file_xyz(win), xyz[inside], atol=5e-4)
    assert len(read_cloud(path, bounds=bounds)) == 5 * 4
    assert len(read_cloud(path, bounds=(0, 0, 1, 1))) == 0  # window off the plot: empty cloud
    with pytest.raises(InvalidInputError, match="bounds"):
        read_cloud(path, bounds=(1, 1, 0, 0))
    with pytest.raises(InvalidInputError, match="buffer_m"):
        read_cloud(path, bounds=bounds, buffer_m=-1)


def test_las_window_attributes_follow_their_points(tmp_path):
    xyz = grid_points()
    path = make_las(tmp_path / "plot.las", xyz, extra={"treeID": np.arange(400, dtype=np.int32)})
    win = read_cloud(path, bounds=(UTM[0] + 2, UTM[1] + 2, UTM[0] + 4, UTM[1] + 3), chunk_size=5)
    ids = win.attributes["treeID"]
    assert_allclose(file_xyz(win), xyz[ids], atol=5e-4)
    assert_array_equal(win.attributes["intensity"], ids % 1000)


def test_read_bounds(tmp_path):
    xyz = grid_points()
    las = make_las(tmp_path / "plot.las", xyz)
    xmin, ymin, xmax, ymax, n = read_bounds(las)
    assert n == 400
    assert_allclose([xmin, ymin, xmax, ymax], [UTM[0], UTM[1], UTM[0] + 19, UTM[1] + 19],
                    atol=5e-4)
    np.save(tmp_path / "plot.npy", xyz)
    assert_allclose(read_bounds(tmp_path / "plot.npy")[:4], [xmin, ymin, xmax, ymax], atol=5e-4)
    assert read_bounds(tmp_path / "plot.npy")[4] == 400


# --- errors ------------------------------------------------------------------------------


def test_missing_file_and_unknown_extension(tmp_path):
    with pytest.raises(InvalidInputError, match="file not found") as err:
        read_cloud(tmp_path / "nope.laz")
    assert "nope.laz" in str(err.value)
    with pytest.raises(InvalidInputError, match="is a folder, not a point-cloud file"):
        read_cloud(tmp_path)
    (tmp_path / "scan.fls").write_bytes(b"x")  # a FARO scan: convert it to E57 or LAZ
    with pytest.raises(UnsupportedFormatError, match=r"\.laz.*\.ply.*\.pcd") as err:
        read_cloud(tmp_path / "scan.fls")
    assert "scan.fls" in str(err.value)
    with pytest.raises(UnsupportedFormatError, match=r"scan\.pcd"):
        write_cloud(PointCloud(np.zeros((3, 3))), tmp_path / "scan.pcd")


def truncated_las(tmp_path):
    data = make_las(tmp_path / "full.las", utm_points(200)).read_bytes()
    path = tmp_path / "cut.las"
    path.write_bytes(data[: len(data) - 1000])
    return path


def truncated_pcd(tmp_path):
    path = tmp_path / "cut.pcd"
    path.write_bytes(pcd_bytes("binary")[:-5])
    return path


def garbage_ply(tmp_path):
    path = tmp_path / "junk.ply"
    path.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex lots\nend_header\n")
    return path


def empty_las(tmp_path):
    return make_las(tmp_path / "empty.las", np.empty((0, 3)))


def empty_csv(tmp_path):
    path = tmp_path / "empty.csv"
    path.write_text("x,y,z\n")
    return path


def nan_csv(tmp_path):
    path = tmp_path / "holes.csv"
    path.write_text("x,y,z\n1,2,3\nnan,2,3\n1,inf,3\n4,5,6\n")
    return path


def two_columns(tmp_path):
    path = tmp_path / "flat.xyz"
    path.write_text("1 2\n3 4\n")
    return path


@pytest.mark.parametrize(
    ("make", "pattern"),
    [(truncated_las, "corrupt or truncated LAS/LAZ"), (truncated_pcd, "truncated PCD"),
     (garbage_ply, "garbage PLY header"), (empty_las, "no points"), (empty_csv, "no points"),
     (nan_csv, "2 of 4 points have NaN or infinite"), (two_columns, "at least 3")],
)
def test_bad_files_raise_one_line_errors_naming_the_file(tmp_path, make, pattern):
    path = make(tmp_path)
    with pytest.raises(InvalidInputError, match=pattern) as err:
        read_cloud(path)
    message = str(err.value)
    assert str(path) in message and "\n" not in message
    assert err.value.__cause__ is None  # library exceptions are not chained into the message
    assert err.value.__context__ is None or err.value.__suppress_context__


def test_truncated_laz(tmp_path):
    data = make_las(tmp_path / "full.laz", utm_points(3000)).read_bytes()
    (tmp_path / "cut.laz").write_bytes(data[: len(data) // 2])
    with pytest.raises(InvalidInputError, match=r"cut\.laz: corrupt or truncated LAS/LAZ"):
        read_cloud(tmp_path / "cut.laz")


def test_crs_is_geographic():
    assert crs_is_geographic('GEOGCRS["ETRS89",DATUM["European Terrestrial Reference System"]]')
    assert crs_is_geographic('GEODCRS["WGS 84",DATUM["World Geodetic System 1984"]]')
    assert crs_is_geographic('COMPD_CS["x",GEOGCS["WGS 84"],VERT_CS["EGM96"]]')
    assert crs_is_geographic("EPSG:4258") and crs_is_geographic("urn:ogc:def:crs:EPSG::4269")
    assert crs_is_geographic("OGC:CRS84")
    assert not crs_is_geographic(WKT_UTM33)
    assert not crs_is_geographic('COMPD_CS["x",PROJCS["UTM",GEOGCS["WGS 84"]],VERT_CS["h"]]')
    assert not crs_is_geographic('PROJCRS["ETRS89 / UTM 32N",BASEGEOGCRS["ETRS89"]]')
    assert not crs_is_geographic("EPSG:25832")
    assert not crs_is_geographic(None) and not crs_is_geographic("")


WKT_FTUS = (
    'PROJCS["NAD83 / North Carolina (ftUS)",GEOGCS["NAD83",DATUM["North_American_Datum_1983",'
    'SPHEROID["GRS 1980",6378137,298.257222101]],PRIMEM["Greenwich",0],'
    'UNIT["degree",0.0174532925199433]],PROJECTION["Lambert_Conformal_Conic_2SP"],'
    'UNIT["US survey foot",0.3048006096012192],AUTHORITY["EPSG","2264"]]'
)


def test_crs_length_unit():
    assert crs_length_unit(WKT_FTUS) == ("US survey foot", 0.3048006096012192)
    assert crs_length_unit('PROJCRS["x",BASEGEOGCRS["y",ANGLEUNIT["degree",0.0174532925199433]],'
                           'CS[Cartesian,2],LENGTHUNIT["foot",0.3048]]') == ("foot", 0.3048)
    # metres across, feet only in the vertical part of a compound CRS
    assert crs_length_unit(f'COMPD_CS["x",{WKT_UTM33},VERT_CS["NAVD88",UNIT["foot",0.3048]]]') == (
        "foot", 0.3048)
    assert crs_length_unit(WKT_UTM33) is None
    assert crs_length_unit('GEOGCS["WGS 84",UNIT["degree",0.0174532925199433]]') is None
    assert crs_length_unit("EPSG:2264") is None and crs_length_unit(None) is None


def test_a_cloud_in_feet_is_refused_before_any_work(tmp_path, small_plot):
    """Coordinates in feet (by the WKT, or LAS GeoTIFF unit keys) would make every length
    wrong: process_plot, fit_stem and process_tiled refuse them in one line; the same cloud in
    metres runs."""
    from macif.tiles import process_tiled

    cloud = read_cloud(small_plot)
    feet = tmp_path / "feet.laz"
    write_cloud(PointCloud(cloud.xyz, offset=cloud.offset, crs_wkt=WKT_FTUS), feet)
    keyed = make_las(tmp_path / "keyed.las", utm_points(3000), version="1.2", point_format=3,
                     vlrs=[geokey_directory([(1024, 1), (3072, 2264), (3076, 9003)])])  # fmt: skip
    for path in (feet, keyed):
        for run in (macif.process_plot, macif.fit_stem):
            with pytest.raises(InvalidInputError, match=r"in US survey foot .*macif measures in "
                               r"metres: reproject the cloud") as err:  # fmt: skip
                run(read_cloud(path))
            assert str(path) in str(err.value) and "\n" not in str(err.value)
        with pytest.raises(InvalidInputError, match=r"in US survey foot"):
            process_tiled(path, tile_size_m=10.0, outdir=tmp_path / "tiles")  # before any tile
        assert not (tmp_path / "tiles").exists()
    metric = make_las(tmp_path / "metric.las", utm_points(3000), version="1.2", point_format=3,
                      vlrs=[geokey_directory([(1024, 1), (3072, 32633), (3076, 9001)])])  # fmt: skip
    assert isinstance(macif.fit_stem(read_cloud(metric)), macif.StemResult)  # metres: not refused


def test_public_names_are_exported_lazily():
    assert macif.read_cloud is read_cloud and macif.write_cloud is write_cloud


# --- real data ---------------------------------------------------------------------------


def test_real_treels_clouds():
    pine = read_cloud(shared_data("treels", "pine.laz"))
    assert len(pine) == 93_520
    assert_array_equal(pine.offset, 0)  # centred near 0: no shift
    assert_array_equal(pine.attributes["return_number"], 1)
    assert pine.attributes["intensity"].dtype == np.uint16
    plot_path = shared_data("treels", "pine_plot.laz")
    plot = read_cloud(plot_path)
    assert len(plot) == 114_024
    assert read_bounds(plot_path)[4] == 114_024
    assert 49 < plot.xyz[:, 2].min() < plot.xyz[:, 2].max() < 70
    window = read_cloud(plot_path, bounds=(2, 2, 4, 4), buffer_m=0.5, chunk_size=20_000)
    mask = (plot.xyz[:, :2] >= 1.5).all(axis=1) & (plot.xyz[:, :2] <= 4.5).all(axis=1)
    assert len(window) == mask.sum() > 0
    assert_array_equal(window.xyz, plot.xyz[mask])


def test_real_treescope_slices_match_header_and_reference():
    reference = shared_data("treescope", "reference_dbh.csv")
    with reference.open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 20
    for row in rows:
        path = reference.parent / row["file"]
        header = path.read_bytes()[:400].decode("ascii", errors="replace")
        n_header = int(header.split("POINTS")[1].split()[0])
        cloud = read_cloud(path)
        assert len(cloud) == n_header == int(row["n_points"]), row["file"]
        assert 1.0 < np.median(cloud.xyz[:, 2]) < 1.6


def test_a_cloud_pickles_with_its_attributes_crs_and_header(tmp_path):
    """A PointCloud travels to worker processes (multiprocessing, joblib, Dask) whole."""
    import pickle

    cloud = PointCloud.from_xyz(np.c_[500000 + np.arange(5.0), 4500000 + np.arange(5.0), np.arange(5.0)],
                                attributes={"intensity": np.arange(5, dtype=np.uint16)},
                                crs_wkt="EPSG:32633 as WKT", source="plot.laz")  # fmt: skip
    back = pickle.loads(pickle.dumps(cloud))
    np.testing.assert_array_equal(back.xyz, cloud.xyz)
    np.testing.assert_array_equal(back.offset, cloud.offset)
    np.testing.assert_array_equal(back.attributes["intensity"], cloud.attributes["intensity"])
    assert back.attributes["intensity"].dtype == np.uint16
    assert (back.crs_wkt, back.source) == (cloud.crs_wkt, cloud.source)
    assert not back.xyz.flags.writeable
    macif.write_cloud(cloud, tmp_path / "plot.laz")
    read = macif.read_cloud(tmp_path / "plot.laz")
    header = pickle.loads(pickle.dumps(read)).las_header
    assert header.point_format.id == read.las_header.point_format.id
    np.testing.assert_array_equal(header.scales, read.las_header.scales)
