"""The DTM as mergeable per-cell reductions: streamed in chunks it equals the in-memory one."""

from __future__ import annotations

import os

import numpy as np
import pytest
from numpy.testing import assert_array_equal

from macif.io import read_cloud, read_xyz_chunk
from macif.segmentation import build_dtm, dtm_from_file, ground_dtm, height_above_ground
from macif.segmentation.ground import _lowest_per_cell, _LowestPerCell, _run_csf


def assert_same_dtm(a, b):
    """Same node lattice and the same heights, to the bit."""
    assert (a.x0_m, a.y0_m, a.resolution_m) == (b.x0_m, b.y0_m, b.resolution_m)
    assert np.array_equal(a.z, b.z)


@pytest.fixture(scope="module")
def in_memory(small_plot):
    """The small plot read whole, and the DTM its heights above ground are measured from."""
    cloud = read_cloud(small_plot)
    _, dtm = height_above_ground(cloud.xyz)
    return cloud, dtm


def _chunks(path, chunk_size):
    """Every chunk of ``path``, each read on its own; past the last one, none."""
    n_chunks = -(-len(read_cloud(path)) // chunk_size)
    assert len(read_xyz_chunk(path, n_chunks, chunk_size=chunk_size)) == 0
    return [read_xyz_chunk(path, k, chunk_size=chunk_size) for k in range(n_chunks)]


@pytest.mark.parametrize("chunk_size", [997, 20_000, 1_000_000])
def test_streamed_dtm_equals_the_in_memory_dtm(small_plot, in_memory, chunk_size):
    cloud, dtm = in_memory
    chunks = _chunks(small_plot, chunk_size)
    assert max(len(c) for c in chunks) == min(chunk_size, len(cloud))
    assert_array_equal(np.concatenate(chunks), cloud.xyz)  # the frame of read_cloud, to the bit
    assert_same_dtm(dtm_from_file(small_plot, chunk_size=chunk_size), dtm)


def test_dtm_from_chunks_read_in_worker_processes_equals_the_in_memory_dtm(
    small_plot, in_memory, tmp_path
):
    # each worker seeks to its chunks; merged in chunk order they give the same DTM, and the
    # first-pass hook sees every chunk once, in whichever process read it
    from functools import partial

    from macif.parallel import ProcessMap

    chunk_size = 20_000
    chunks = _chunks(small_plot, chunk_size)
    marks, raw = tmp_path / "marks", tmp_path / "raw"
    marks.mkdir()
    raw.mkdir()
    with ProcessMap(2) as pool:
        dtm = dtm_from_file(
            small_plot, chunk_size=chunk_size, task_map=pool,
            on_first_pass=partial(_mark_chunk, marks), scratch_dir=raw,
        )  # fmt: skip
    assert_same_dtm(dtm, in_memory[1])
    assert sorted(int(p.name.split(".")[0]) for p in marks.iterdir()) == list(range(len(chunks)))
    # the second pass read the raw copies the first wrote: the same coordinates, to the bit
    copies = sorted(raw.glob("chunk.*.xyz"))
    assert len(copies) == len(chunks)
    assert_array_equal(np.fromfile(copies[-1]).reshape(-1, 3), chunks[-1])


def test_dtm_from_a_file_read_whole_equals_the_in_memory_dtm(small_plot, tmp_path):
    from macif.io import reads_in_chunks, write_cloud

    path = tmp_path / "plot.ply"
    write_cloud(read_cloud(small_plot), path)
    assert not reads_in_chunks(path) and reads_in_chunks(small_plot)
    assert_same_dtm(dtm_from_file(path, chunk_size=997), ground_dtm(read_cloud(path).xyz))


def _mark_chunk(folder, xyz, k):
    (folder / f"{k}.{os.getpid()}").write_text(str(len(xyz)))


def test_dtm_nodes_sit_on_a_lattice_fixed_in_the_frame(in_memory):
    cloud, dtm = in_memory
    assert dtm.x0_m / dtm.resolution_m == round(dtm.x0_m / dtm.resolution_m)
    assert dtm.y0_m / dtm.resolution_m == round(dtm.y0_m / dtm.resolution_m)
    assert_same_dtm(ground_dtm(cloud.xyz), dtm)
    # a window of the same ground: its nodes are nodes of the whole, and far from its edges
    # (spike filter window, no holes) they take the same heights
    x, y = np.meshgrid(np.arange(0.013, 12, 0.05), np.arange(0.021, 9, 0.05))
    ground = np.c_[x.ravel(), y.ravel(), 0.1 * x.ravel() + np.sin(y.ravel())]
    whole = build_dtm(ground, resolution_m=0.5)
    part = build_dtm(ground[(ground[:, 0] > 3.3) & (ground[:, 1] > 2.2)], resolution_m=0.5)
    j, i = round((part.x0_m - whole.x0_m) / 0.5), round((part.y0_m - whole.y0_m) / 0.5)
    assert (j, i) == (7, 4)
    assert_array_equal(part.z[3:-3, 3:-3], whole.z[i + 3 : -3, j + 3 : -3])


def test_lowest_per_cell_merges_chunks_and_keeps_the_first_of_equal_heights():
    rng = np.random.default_rng(4)
    xyz = np.c_[rng.uniform(-3, 3, (5000, 2)), np.round(rng.uniform(0, 1, 5000), 1)]
    whole = _LowestPerCell(0.25)
    whole.add(xyz)
    for size in (1, 7, 1000):
        chunked = _LowestPerCell(0.25)
        for start in range(0, len(xyz), size):
            chunked.add(xyz[start : start + size])
        assert_array_equal(chunked.points, whole.points)
    # every cell's point is its lowest, and of equal heights the one that comes first
    cell = np.floor(xyz[:, :2] / 0.25)
    for point in whole.points[:: 50]:
        same = np.flatnonzero((cell == np.floor(point[:2] / 0.25)).all(axis=1))
        first_lowest = same[np.argmin(xyz[same, 2])]  # argmin: the first of equal minima
        assert_array_equal(point, xyz[first_lowest])


def test_cloth_does_not_depend_on_the_openmp_thread_count(in_memory):
    import ctypes

    import CSF

    try:
        openmp = ctypes.CDLL(CSF._CSF.__file__)
        threads = openmp.omp_get_max_threads()
    except (OSError, AttributeError):
        pytest.skip("CSF built without OpenMP")
    cloud, _ = in_memory
    lowest = _lowest_per_cell(cloud.xyz, 0.125)
    options = {"cloth_resolution_m": 0.5, "class_threshold_m": 0.1, "rigidness": 2,
               "slope_smooth": True, "iterations": 500}
    masks = []
    try:
        for n in (1, 4):  # left to itself, CSF finds other ground here on 4 threads than on 1
            openmp.omp_set_num_threads(n)
            masks.append(_run_csf(lowest, **options))
    finally:
        openmp.omp_set_num_threads(threads)
    assert_array_equal(*masks)


def _rolling_ground(rng, x0, y0, side_m, n):
    """``n`` points on a gently sloping ground square of ``side_m`` at ``(x0, y0)``, with 1 m of
    clutter above it, and the ground's height function."""
    def height(x, y):
        return 100.0 + 0.05 * x + 0.2 * np.sin(y / 3.0)

    xy = rng.uniform(0, side_m, (n, 2)) + np.array([x0, y0])
    z = height(xy[:, 0], xy[:, 1]) + rng.uniform(0, 1, n) * (rng.uniform(size=n) < 0.5)
    return np.c_[xy, z], height


def test_stray_points_far_away_get_no_cloth_and_do_not_stretch_the_dtm(caplog):
    """A ghost cluster 690 m from a 20 m plot (what made CSF drape a 0.5 m cloth over the whole
    box for over 13 minutes) is left out of the ground, with a warning; the plot's DTM is the
    DTM without it."""
    rng = np.random.default_rng(3)
    plot, _ = _rolling_ground(rng, 0.0, 0.0, 20.0, 40_000)
    ghost = np.c_[rng.uniform(0.0, 0.3, (68, 2)) + np.array([0.0, 690.0]), rng.uniform(104, 105, 68)]
    with caplog.at_level("WARNING", logger="macif.segmentation.ground"):
        dtm = ground_dtm(np.r_[plot, ghost])
    assert "more than 5 m from the rest of the cloud" in caplog.text
    assert dtm.z.shape[0] * dtm.resolution_m < 25  # the raster spans the plot, not 690 m
    assert_same_dtm(dtm, ground_dtm(plot))


def test_two_plots_far_apart_each_get_their_own_ground():
    """Two plots 200 m apart in one file: each is an island with its own cloth and both are
    ground, at their heights."""
    rng = np.random.default_rng(4)
    a, height = _rolling_ground(rng, 0.0, 0.0, 15.0, 30_000)
    b, _ = _rolling_ground(rng, 200.0, 0.0, 15.0, 30_000)
    dtm = ground_dtm(np.r_[a, b])
    probe = np.array([[7.5, 7.5], [207.5, 7.5]])
    assert np.allclose(dtm.height_at(probe), height(probe[:, 0], probe[:, 1]), atol=0.05)
