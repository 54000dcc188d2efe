"""Reading E57 (terrestrial scanners' exchange format) through pye57: scans, poses, precision."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest
from click.testing import CliRunner

from macif import InvalidInputError, MissingDependencyError, read_cloud
from macif.cli import cli
from macif.simulate import simulate_stem

pye57 = pytest.importorskip("pye57")


def _write(path, scans):
    """An E57 of ``scans``: (xyz, extra fields, translation or None) each (pye57 writes 32-bit
    floats, so tests keep coordinates near the origin)."""
    with pye57.E57(str(path), mode="w") as e57:
        for xyz, extra, translation in scans:
            data = {"cartesianX": xyz[:, 0], "cartesianY": xyz[:, 1], "cartesianZ": xyz[:, 2],
                    **extra}  # fmt: skip
            pose = {} if translation is None else {
                "translation": np.asarray(translation, dtype=float),
                "rotation": np.array([1.0, 0.0, 0.0, 0.0]),
            }
            e57.write_scan_raw(data, **pose)
    return path


def test_scans_are_stacked_in_the_files_frame_with_their_fields(tmp_path):
    rng = np.random.default_rng(0)
    a, b = rng.uniform(0, 5, (300, 3)), rng.uniform(0, 5, (200, 3))
    color = {c: rng.integers(0, 255, 200).astype(np.uint8) for c in ("colorRed", "colorGreen", "colorBlue")}
    path = _write(tmp_path / "two.e57", [
        (a, {"intensity": rng.uniform(0, 1, 300), **{c: v[:100].repeat(3) for c, v in color.items()}}, None),
        (b - [2.0, 0, 0], {"intensity": rng.uniform(0, 1, 200), **color}, [2.0, 0.0, 0.0]),
    ])  # fmt: skip
    cloud = read_cloud(path)
    np.testing.assert_allclose(cloud.xyz + cloud.offset, np.r_[a, b], atol=1e-5)  # 32-bit floats
    assert sorted(cloud.attributes) == ["blue", "green", "intensity", "red"]
    np.testing.assert_array_equal(cloud.attributes["red"][300:], color["colorRed"])


def test_a_stem_from_e57_is_measured(tmp_path):
    stem = simulate_stem(dbh_m=0.3, rng=1)
    path = _write(tmp_path / "stem.e57", [(stem.xyz, {}, None)])
    res = CliRunner().invoke(cli, ["stem", str(path), "--json"])
    assert res.exit_code == 0, res.output
    assert abs(json.loads(res.output)["dbh_m"] - stem.dbh_m) < 0.01


def test_coarse_and_corrupt_files_are_one_line_errors(tmp_path):
    far = np.c_[np.full(50, 512_000.0), np.full(50, 5_123_000.0), np.linspace(0, 2, 50)]
    far[:, :2] += np.random.default_rng(0).uniform(0, 1, (50, 2))
    with pytest.raises(InvalidInputError, match=r"x is stored as 32-bit floats up to 512001 m, "
                                                r"which step by 3\.1 cm"):  # fmt: skip
        read_cloud(_write(tmp_path / "utm.e57", [(far, {}, None)]))
    bad = tmp_path / "bad.e57"
    bad.write_bytes(b"ASTM-E57" + bytes(200))
    with pytest.raises(InvalidInputError, match=r"bad\.e57: corrupt or unreadable E57") as err:
        read_cloud(bad)
    assert "\n" not in str(err.value) and len(str(err.value)) < 300


def test_without_pye57_the_error_says_how_to_install_it(tmp_path, monkeypatch):
    path = _write(tmp_path / "one.e57", [(np.random.default_rng(0).uniform(0, 1, (20, 3)), {}, None)])
    monkeypatch.setitem(sys.modules, "pye57", None)
    with pytest.raises(MissingDependencyError, match=r"pip install 'macif\[e57\]'"):
        read_cloud(path)
