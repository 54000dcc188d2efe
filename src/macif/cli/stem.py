"""``macif stem FILE``: measure one stem (DBH, centre, lean, the stem profile)."""

from __future__ import annotations

import json
import math
import tempfile
from pathlib import Path
from typing import Any

import click

from ._common import (
    breast_height_option,
    friendly_errors,
    isolate_option,
    method_option,
    outdir_option,
    prepare_kernels,
    seed_option,
    verbosity_options,
)

#: A cloud whose lowest point is outside this range (metres) has elevations, not heights, as z.
HEIGHT_Z_MIN_RANGE_M = (-1.0, 2.0)
#: Heights of such a cloud are measured above its ground (:func:`macif.segmentation.
#: height_above_ground`, the ground model of ``macif run``), or, when it has none (a stem cut
#: above the ground), above this quantile of its z (its lowest points, robust to a few noise
#: points below the ground).
LOWEST_QUANTILE = 0.001
#: A cloud wider than this (metres, x or y) holds more than one tree: the output says to use
#: ``macif run`` for a plot.
PLOT_EXTENT_M = 15.0


def _elevation_heights(cloud: Any) -> tuple[Any, str]:
    """The cloud with heights above its ground (its lowest points when it has no ground),
    for a cloud whose z is elevation, and the words for where they come from."""
    import numpy as np

    from ..errors import InvalidInputError, NoTreesFoundError
    from ..segmentation import height_above_ground

    advice = "z looks like elevation; pass --z0-field for a height-above-ground field of your own"
    try:
        hag, _ = height_above_ground(cloud.xyz)
        return cloud.with_attributes(HeightAboveGround=hag), (
            f"the cloud's ground (cloth filter and DTM, as macif run): {advice}"
        )
    except (NoTreesFoundError, InvalidInputError):  # no ground in the cloud: its lowest points
        z = np.asarray(cloud.xyz[:, 2], dtype=np.float64) + float(cloud.offset[2])
        base = float(np.quantile(z, LOWEST_QUANTILE))
        return cloud.with_attributes(HeightAboveGround=z - base), (
            f"lowest points (z {base:.2f} m; the cloud has no ground): {advice}"
        )


def _plot_note(cloud: Any, result: Any) -> str | None:
    """A note when the cloud is wider than one tree (:data:`PLOT_EXTENT_M`), else None."""
    from .._arrays import column_max, column_min

    if not len(cloud.xyz):
        return None
    dx, dy = (column_max(cloud.xyz) - column_min(cloud.xyz))[:2]
    if max(dx, dy) <= PLOT_EXTENT_M:
        return None
    found = (
        f"this is the stem found at x {result.x_m:.1f}, y {result.y_m:.1f}; "
        if math.isfinite(result.x_m) and math.isfinite(result.y_m)
        else ""
    )
    return (
        f"the cloud spans {dx:.0f} x {dy:.0f} m, more than one tree: {found}for a plot, macif "
        "run measures every tree"
    )


def _with_heights(cloud: Any, z0_field: str | None) -> tuple[Any, str]:
    """The cloud with heights above ground fit_stem can use, and where they come from."""
    import numpy as np

    from ..errors import InvalidInputError

    if z0_field is not None:
        if z0_field not in cloud.attributes:
            have = ", ".join(sorted(cloud.attributes)) or "none"
            raise InvalidInputError(
                f"--z0-field {z0_field!r} is not an attribute of the cloud (it has: {have})"
            )
        return cloud.with_attributes(HeightAboveGround=cloud.attributes[z0_field]), f"field {z0_field}"
    if cloud.height_field is not None:
        return cloud, f"field {cloud.height_field}"
    z = np.asarray(cloud.xyz[:, 2], dtype=np.float64) + float(cloud.offset[2])
    lo, hi = HEIGHT_Z_MIN_RANGE_M
    if len(z) and not lo <= float(z.min()) <= hi:
        return _elevation_heights(cloud)
    return cloud, "z"


def _cm(value_m: float) -> str:
    return f"{100 * value_m:.1f} cm" if math.isfinite(value_m) else "n/a"


def _summary(result: object, name: str) -> str:
    """The readable terminal summary of a StemResult."""
    import numpy as np

    res = result  # StemResult; typed loosely so this module does not import the library eagerly
    lines = [
        f"{name}: method {res.method}, seed {res.seed}, macif {res.version}",  # type: ignore[attr-defined]
        f"  DBH {_cm(res.dbh_m)} ({res.dbh_status}, quality {res.dbh_quality}; "  # type: ignore[attr-defined]
        f"95 % interval {_cm(res.dbh_ci_low_m)} - {_cm(res.dbh_ci_high_m)})",  # type: ignore[attr-defined]
        f"  centre x {res.x_m:.3f} m, y {res.y_m:.3f} m",  # type: ignore[attr-defined]
        f"  lean {res.lean_deg:.1f} deg towards {res.lean_azimuth_deg:.0f} deg"  # type: ignore[attr-defined]
        if math.isfinite(res.lean_deg)  # type: ignore[attr-defined]
        else "  lean n/a",
        f"  taper {100 * res.taper_m_per_m:.2f} cm/m, volume {res.volume_m3:.4f} m3, "  # type: ignore[attr-defined]
        f"z {res.z_min_m:.2f}-{res.z_max_m:.2f} m"  # type: ignore[attr-defined]
        if math.isfinite(res.taper_m_per_m)  # type: ignore[attr-defined]
        else "  taper, volume n/a",
        "  sections: " + ", ".join(f"{k} {v}" for k, v in res.status_counts().items()),  # type: ignore[attr-defined]
    ]
    if res.message:  # type: ignore[attr-defined]
        lines.append(f"  note: {res.message}")  # type: ignore[attr-defined]
    sec = res.sections  # type: ignore[attr-defined]
    z = np.asarray(sec["z_m"], dtype=float)
    if len(z):
        lines.append("  height_m  diameter_cm  status")
        heights = np.arange(math.ceil(z.min()), math.floor(z.max()) + 1)
        for h in heights if len(heights) else [res.params["breast_height_m"]]:  # type: ignore[attr-defined]
            k = int(np.argmin(np.abs(z - h)))
            lines.append(f"  {z[k]:8.2f}  {_cm(float(sec['diameter_m'][k])):>11}  {sec['status'][k]}")
    return "\n".join(lines)


@click.command(name="stem")
@click.argument("file", type=click.Path(dir_okay=False, path_type=Path))
@method_option
@isolate_option
@seed_option
@breast_height_option
@click.option("--z0-field", default=None,
              help="Attribute holding height above ground (default: a known height field, "
              "else z; a z that looks like elevation is measured from the lowest points).")
@click.option("--json", "as_json", is_flag=True, help="Print only the JSON result.")
@outdir_option("Write sections.csv, stem.json and stem.png here.")
@verbosity_options
@friendly_errors
def stem(file: Path, method: str, isolate: str, seed: int, breast_height: float,
         z0_field: str | None, as_json: bool, outdir: str | None) -> None:
    """Measure one stem in FILE: DBH and the stem profile.

    Heights above ground come from --z0-field, a known height field (Z0, HeightAboveGround,
    ...), or z; when z looks like elevation, from the cloud's ground (the cloth filter and DTM
    of macif run), or its lowest points when it has no ground (said in the output).
    """
    from .. import fit_stem, read_cloud

    cloud, heights = _with_heights(read_cloud(file), z0_field)
    prepare_kernels()
    result = fit_stem(cloud, method, seed=seed, breast_height=breast_height, isolate=isolate)  # type: ignore[arg-type]
    note = _plot_note(cloud, result)
    extra = {"heights_from": heights, **({"note": note} if note else {})}
    payload = json.dumps({**result.to_dict(), **extra}, allow_nan=False)
    folder = None if outdir is None else Path(outdir)
    if folder is not None:
        from .._atomic import atomic_write_text
        from ..figures import plot_stem

        # write everything beside the target first, then move into place: nothing half-written
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=folder, prefix=".stem.") as tmp:
            staged = Path(tmp)
            result.sections.to_csv(staged / "sections.csv")
            atomic_write_text(staged / "stem.json", payload + "\n")
            plot_stem(cloud, result, path=staged / "stem.png")
            for name in ("sections.csv", "stem.json", "stem.png"):
                (staged / name).replace(folder / name)
    if as_json:
        click.echo(payload)
    else:
        click.echo(_summary(result, file.name))
        if note:
            click.echo(f"  note: {note}")
        click.echo(f"  heights from: {heights}")
        if folder is not None:
            click.echo(f"  wrote {folder / 'sections.csv'}, {folder / 'stem.json'}, {folder / 'stem.png'}")
