"""Tiles: the plan, core ownership, the plot's DTM shared by the tiles, and a tree straddling two
tiles measured once, as untiled."""

from __future__ import annotations

import numpy as np
import pytest

from macif.errors import InvalidInputError
from macif.inventory import ground_cells, merge_cells, stand_table
from macif.io import read_bounds, read_cloud, write_cloud
from macif.pipeline import PlotConfig, process_plot
from macif.tiles import TILE_ID_STRIDE, pair_trees_by_position, plan_tiles, process_tiled


def test_plan_covers_bounds_with_disjoint_cores():
    tiles = plan_tiles((10.0, 20.0, 110.0, 95.0), tile_size_m=30.0, buffer_m=5.0)
    assert len(tiles) == 4 * 3
    assert [t.index for t in tiles] == list(range(12))
    rng = np.random.default_rng(0)
    x, y = rng.uniform(10, 110, 5000), rng.uniform(20, 95, 5000)
    x[:4], y[:4] = [10.0, 110.0, 40.0, 110.0], [20.0, 95.0, 50.0, 20.0]  # corners and an edge
    owners = np.sum([t.in_core(x, y) for t in tiles], axis=0)
    assert np.all(owners == 1)
    t = tiles[5]
    assert t.buffered == (t.core[0] - 5, t.core[1] - 5, t.core[2] + 5, t.core[3] + 5)


def test_last_strip_narrower_than_the_buffer_joins_the_one_before():
    tiles = plan_tiles((0.0, 0.0, 103.0, 40.0), tile_size_m=50.0, buffer_m=10.0)
    assert len(tiles) == 2 and tiles[1].core[2] == pytest.approx(103.0)
    assert len(plan_tiles((0.0, 0.0, 111.0, 40.0), tile_size_m=50.0, buffer_m=10.0)) == 3
    assert len(plan_tiles((0.0, 0.0, 100.5, 40.0), tile_size_m=50.0, buffer_m=0.0)) == 3


@pytest.mark.parametrize(("tile_size_m", "buffer_m"), [(5.0, 2.0), (3.0, 7.0), (50.0, 10.0)])
def test_cut_tiles_hold_exactly_their_window_in_file_order(
    small_plot, tmp_path, tile_size_m, buffer_m
):
    # what a tile reads from its cut files is what reading its window of the input gives
    from macif.io import read_xyz_chunk
    from macif.tiles import _fields_of, _TileCutter

    bounds = read_bounds(small_plot)
    tiles = plan_tiles(bounds, tile_size_m=tile_size_m, buffer_m=buffer_m)
    cutter = _TileCutter(tiles, _fields_of(small_plot, bounds), tmp_path)
    for k in range(-(-bounds[4] // 997)):
        cutter(read_xyz_chunk(small_plot, k, chunk_size=997), k)
    n_cut = 0
    for tile in tiles:
        window = read_cloud(small_plot, bounds=tile.buffered)
        cut = cutter.points(tile)
        cloud = cut.read(small_plot)
        assert cut.n_points == len(cloud) == len(window)
        np.testing.assert_array_equal(cloud.xyz, window.xyz)
        np.testing.assert_array_equal(cloud.offset, window.offset)
        assert cloud.crs_wkt == window.crs_wkt and cloud.source == window.source
        n_cut += cut.n_points
    assert n_cut >= len(read_cloud(small_plot))
    cutter.check_complete(len(read_cloud(small_plot)))
    (tmp_path / "seen.000000000").unlink()  # a chunk cut where this process cannot see it
    with pytest.raises(InvalidInputError, match="do not share it"):
        cutter.check_complete(len(read_cloud(small_plot)))


def test_core_edge_is_half_open():
    a, b = plan_tiles((0.0, 0.0, 20.0, 10.0), tile_size_m=10.0, buffer_m=0.0)
    assert not a.in_core(10.0, 5.0) and b.in_core(10.0, 5.0)


@pytest.mark.parametrize(
    "kwargs", [{"tile_size_m": 0.0, "buffer_m": 1.0}, {"tile_size_m": 10.0, "buffer_m": -1.0}]
)
def test_plan_rejects_bad_sizes(kwargs):
    with pytest.raises(InvalidInputError):
        plan_tiles((0, 0, 10, 10), **kwargs)


@pytest.mark.parametrize("method", ["lsq", "macif"])
def test_straddling_tree_reported_once_with_untiled_dbh(small_plot, tmp_path, method):
    # the tiles measure heights above the plot's DTM, the one the untiled run builds, and trees
    # are seeded by position: every tree is measured as untiled, MACiF's random refits too
    config = PlotConfig(method=method, plot_radius_m=5.0)
    whole = process_plot(small_plot, config=config)
    xmin = read_bounds(small_plot)[0]
    # cut the plot through the stem of a tree (not its centre): it straddles two tiles
    k = int(np.argmax(np.asarray(whole.trees["dbh_m"])))
    x_tree = float(whole.trees["x_m"][k])
    cut = x_tree + 0.25 * float(whole.trees["dbh_m"][k])
    tiled = process_tiled(
        small_plot, tile_size_m=cut - xmin, buffer_m=6.0, config=config, outdir=tmp_path
    )
    assert len(tiled.tiles) >= 2 and not any(t.error for t in tiled.tiles)
    assert len(tiled.trees) == len(whole.trees)
    ia, ib, dist = pair_trees_by_position(whole.trees, tiled.trees)
    assert len(ia) == len(whole.trees)
    assert dist.max() < 1e-9
    for column in ("dbh_m", "dbh_ci_low_m", "dbh_ci_high_m"):
        np.testing.assert_allclose(
            np.asarray(tiled.trees[column])[ib], np.asarray(whole.trees[column])[ia], rtol=0,
            atol=1e-9,
        )
    # the plot, in_plot and the stand are the untiled run's (the same functions, merged trees)
    assert tiled.plot.area_ha == whole.plot.area_ha
    assert tiled.plot.center_m == pytest.approx(whole.plot.center_m, abs=1e-6)
    np.testing.assert_array_equal(
        np.asarray(tiled.trees["in_plot"])[ib], np.asarray(whole.trees["in_plot"])[ia]
    )
    assert 0 < np.sum(whole.trees["in_plot"]) < len(whole.trees)  # the circle leaves trees out
    stands = [stand_table(t.trees, t.plot.area_ha, area_source="circle") for t in (whole, tiled)]
    assert stands[0].rows()[0] == pytest.approx(stands[1].rows()[0])
    xy = whole.cloud.xyz[:, :2] + whole.cloud.offset[:2]
    np.testing.assert_array_equal(
        merge_cells([t.ground_cells for t in tiled.tiles]),
        ground_cells(xy, whole.height_above_ground_m),
    )
    # the straddling tree belongs to the tile left of the cut (its centre is there), once
    near = np.abs(np.asarray(tiled.trees["x_m"]) - x_tree) < 0.05
    assert near.sum() == 1
    owner = tiled.tiles[int(tiled.trees["tree_id"][near][0]) // TILE_ID_STRIDE].tile
    assert owner.core[2] == pytest.approx(cut)
    ids = np.asarray(tiled.trees["tree_id"])
    assert len(np.unique(ids)) == len(ids)
    assert set(np.asarray(tiled.sections["tree_id"]).tolist()) <= set(ids.tolist())
    per_tile = sorted((tmp_path / "tiles").glob("*/trees.csv"))
    assert len(per_tile) == len(tiled.tiles)
    record = tiled.run_record()
    assert record["timings_s"]["ground"] > 0  # the plot's DTM, before the tiles
    assert record["peak_memory_mb"]["worker_max"] > 0
    assert record["tiling"] == {"tile_size_m": cut - xmin, "buffer_m": 6.0}
    assert not list(tmp_path.glob(".macif-tiles-*"))  # the cut points are removed


def test_scratch_left_by_an_interrupted_run_is_removed(tmp_path):
    from macif.tiles import _scratch_folder

    stale = tmp_path / ".macif-tiles-old"
    stale.mkdir()
    (stale / "tile_000_000.000000000.xyz").write_bytes(b"\0" * 24)
    with _scratch_folder(tmp_path) as folder:
        assert folder.parent == tmp_path and not stale.exists()
    assert not list(tmp_path.iterdir())


def test_tile_without_trees_is_empty_not_failed(small_plot):
    tiled = process_tiled(
        small_plot, tile_size_m=4.0, buffer_m=0.5, config=PlotConfig(method="lsq")
    )
    assert not any(t.error for t in tiled.tiles)
    assert any(len(t.trees) == 0 for t in tiled.tiles)


def test_tiles_take_heights_from_a_height_field_without_a_dtm(small_plot, tmp_path):
    config = PlotConfig(method="lsq")
    whole = process_plot(small_plot, config=config)
    normalised = tmp_path / "normalised.laz"
    write_cloud(read_cloud(small_plot), normalised, attributes={"hag": whole.height_above_ground_m})
    tiled = process_tiled(normalised, tile_size_m=8.0, buffer_m=4.0, config=config)
    assert "ground" not in tiled.timings_s  # no DTM: the field is the height above ground
    assert not any(t.error for t in tiled.tiles)
    ia, ib, _ = pair_trees_by_position(whole.trees, tiled.trees)
    assert len(ia) == len(whole.trees) == len(tiled.trees)
    np.testing.assert_allclose(
        np.asarray(tiled.trees["dbh_m"])[ib], np.asarray(whole.trees["dbh_m"])[ia], rtol=0,
        atol=1e-9,
    )


def test_tiling_refuses_to_fill_the_disk(small_plot, tmp_path, monkeypatch):
    import shutil

    import macif.tiles

    usage = shutil.disk_usage(tmp_path)
    monkeypatch.setattr(
        macif.tiles.shutil, "disk_usage", lambda _: usage._replace(free=1_000_000)
    )
    with pytest.raises(InvalidInputError, match="GB free; write the outputs"):
        process_tiled(small_plot, tile_size_m=8.0, buffer_m=4.0, outdir=tmp_path)
    assert not list(tmp_path.glob(".macif-tiles-*"))



def test_a_tile_fits_only_the_trees_standing_by_its_core(small_plot, monkeypatch):
    # the buffer's trees are context, fitted only by the tile that owns them: the fits follow
    # the plot's trees, not the tiles' windows, and the trees are still the untiled ones
    import macif.pipeline as pipeline

    fits: list[int] = []
    measure = pipeline.measure_tree

    def counted(*args):
        fits.append(args[2])
        return measure(*args)

    monkeypatch.setattr(pipeline, "measure_tree", counted)
    config = PlotConfig(method="lsq")
    whole = process_plot(small_plot, config=config)
    fits.clear()
    # 8 tiles of 4 m, each window (4 + 2 x 3.5 m) holding most of the 16 m x 8 m plot's 4 trees
    tiled = process_tiled(small_plot, tile_size_m=4.0, buffer_m=3.5, config=config)
    assert len(tiled.tiles) == 8 and not tiled.failures

    def holding(grow_m: float) -> int:  # (tile, tree) pairs, trees in the core grown by grow_m
        x, y = np.asarray(whole.trees["x_m"]), np.asarray(whole.trees["y_m"])
        return sum(
            int(np.sum((x >= c[0] - grow_m) & (x < c[2] + grow_m)
                       & (y >= c[1] - grow_m) & (y < c[3] + grow_m)))
            for c in (t.tile.core for t in tiled.tiles)
        )  # fmt: skip

    assert len(whole.trees) <= len(fits) <= holding(1.5) < holding(3.5)
    ia, ib, dist = pair_trees_by_position(whole.trees, tiled.trees)
    assert len(ia) == len(whole.trees) and dist.max() < 1e-9
    np.testing.assert_array_equal(
        np.asarray(tiled.trees["dbh_m"])[ib], np.asarray(whole.trees["dbh_m"])[ia]
    )


def test_tiles_much_smaller_than_their_buffer_are_warned_of(caplog):
    from macif.tiles import MAX_TILE_OVERLAP, _warn_of_overlap

    bounds = (0.0, 0.0, 30.0, 30.0)
    with caplog.at_level("WARNING", logger="macif.tiles"):
        _warn_of_overlap(plan_tiles(bounds, tile_size_m=1.0, buffer_m=10.0), bounds, 1.0, 10.0)
    (record,) = caplog.records
    assert "841 tiles of 1 m with a 10 m buffer process every point about" in record.message
    assert float(record.message.split("about ")[1].split()[0]) > MAX_TILE_OVERLAP
    caplog.clear()
    with caplog.at_level("WARNING", logger="macif.tiles"):  # the default tiles: nothing to say
        _warn_of_overlap(plan_tiles(bounds, tile_size_m=50.0, buffer_m=10.0), bounds, 50.0, 10.0)
        _warn_of_overlap(plan_tiles(bounds, tile_size_m=8.0, buffer_m=4.0), bounds, 8.0, 4.0)
    assert not caplog.records
