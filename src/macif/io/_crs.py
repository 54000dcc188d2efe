"""Coordinate reference systems: is a CRS geographic (degrees), its length unit, and the CRS of
LAS VLRs."""

from __future__ import annotations

import re
from collections.abc import Iterable
from typing import Any

from ..errors import InvalidInputError

#: Common geographic (degree) EPSG codes: WGS 84 (2-D, 3-D), ETRS89, NAD83 and realisations,
#: NAD27, GDA94, GDA2020, SIRGAS 2000, CGCS2000, JGD2000/2011, ED50, OSGB36, DHDN, NZGD2000,
#: RGF93, Hartebeesthoek94, Belge 1972.
GEOGRAPHIC_EPSG: frozenset[int] = frozenset(
    {4326, 4979, 4258, 4937, 4269, 4759, 6318, 4617, 4267, 4283, 7844, 4674, 4490, 4612, 6668,
     4230, 4277, 4314, 4167, 4171, 4148, 4313}
)
_GEOGRAPHIC_KEYWORDS = ("GEOGCS", "GEOGCRS", "GEODCRS", "GEOGRAPHICCRS", "GEODETICCRS")
_PROJECTED_KEYWORDS = ("PROJCS", "PROJCRS", "PROJECTEDCRS")
_COMPOUND_KEYWORDS = ("COMPD_CS", "COMPOUNDCRS", "COMPDCS")
_KEYWORD = re.compile(r"([A-Za-z_]+)\s*[\[(]")
_EPSG = re.compile(r"EPSG:{1,2}(?:[\d.]*:)?(\d+)\s*$", re.IGNORECASE)

#: GeoTIFF keys (OGC 19-008r4): model type, and the EPSG codes of the geographic and projected CRS.
GT_MODEL_TYPE_GEOKEY = 1024
GEOGRAPHIC_TYPE_GEOKEY = 2048
PROJECTED_CS_TYPE_GEOKEY = 3072


def crs_is_geographic(wkt: str | None) -> bool:
    """Whether a CRS (WKT1/WKT2, or an ``"EPSG:NNNN"`` code) has coordinates in degrees.

    True for a top-level ``GEOGCS``/``GEOGCRS``/``GEODCRS`` (also as the horizontal part of a
    compound CRS), ``OGC:CRS84``, and common geographic EPSG codes (:data:`GEOGRAPHIC_EPSG`);
    False for projected CRSs, unknown codes and ``None``.

    >>> crs_is_geographic('GEOGCS["WGS 84",DATUM["WGS_1984",SPHEROID["WGS 84",6378137,298.25]]]')
    True
    >>> crs_is_geographic('PROJCS["WGS 84 / UTM zone 33N",GEOGCS["WGS 84"],UNIT["metre",1]]')
    False
    >>> crs_is_geographic("EPSG:4326"), crs_is_geographic("EPSG:32633"), crs_is_geographic(None)
    (True, False, False)
    """
    if not wkt or not wkt.strip():
        return False
    text = wkt.strip()
    if "CRS84" in text.upper():
        return True
    keywords = [k.upper() for k in _KEYWORD.findall(text)]
    if not keywords:
        return epsg_code(text) in GEOGRAPHIC_EPSG
    if keywords[0] in _COMPOUND_KEYWORDS:
        keywords = [k for k in keywords if k in _GEOGRAPHIC_KEYWORDS + _PROJECTED_KEYWORDS]
    return bool(keywords) and keywords[0] in _GEOGRAPHIC_KEYWORDS


#: WKT length-unit entries: ``LENGTHUNIT["name", metres per unit`` (WKT2) and ``UNIT["name",
#: factor`` (WKT1, where angle units are ``UNIT`` too).
_UNIT = re.compile(r'\b(LENGTHUNIT|ANGLEUNIT|SCALEUNIT|TIMEUNIT|UNIT)\s*\[\s*"([^"]*)"\s*,\s*([-+0-9.eE]+)')
_ANGLE_UNIT_NAMES = ("degree", "radian", "grad", "gon", "arc", "minute", "second", "mil")
#: GeoTIFF keys (OGC 19-008r4) of the projected and vertical length units, and the EPSG unit
#: codes of lengths other than the metre (9001) that LAS files use.
PROJ_LINEAR_UNITS_GEOKEY = 3076
VERTICAL_UNITS_GEOKEY = 4099
FOOT_UNITS: dict[int, tuple[str, float]] = {
    9002: ("foot", 0.3048),
    9003: ("US survey foot", 1200 / 3937),
    9005: ("Clarke's foot", 0.3047972654),
    9070: ("British foot (1865)", 0.30480083333333335),
    9095: ("British foot (Sears 1922)", 0.3047994715386762),
}


def crs_length_unit(wkt: str | None) -> tuple[str, float] | None:
    """The first length unit of a WKT CRS (WKT1 or WKT2, its vertical part included) that is
    not the metre: its name and metres per unit; None when every length is in metres or the
    text names no unit (an ``"EPSG:NNNN"`` code).

    >>> crs_length_unit('PROJCS["NAD83 / North Carolina (ftUS)",GEOGCS["NAD83",'
    ...                 'UNIT["degree",0.0174532925199433]],UNIT["US survey foot",0.3048006096012192]]')
    ('US survey foot', 0.3048006096012192)
    >>> crs_length_unit('PROJCS["WGS 84 / UTM zone 33N",GEOGCS["WGS 84"],UNIT["metre",1]]') is None
    True
    """
    for kind, name, factor in _UNIT.findall(wkt or ""):
        kind = kind.upper()
        if kind in ("ANGLEUNIT", "SCALEUNIT", "TIMEUNIT"):
            continue
        if kind == "UNIT" and any(a in name.lower() for a in _ANGLE_UNIT_NAMES):
            continue
        try:
            metres = float(factor)
        except ValueError:
            continue
        if abs(metres - 1.0) > 1e-9:
            return name, metres
    return None


def geokey_length_unit(vlrs: Iterable[Any]) -> tuple[str, float] | None:
    """The non-metre length unit (:data:`FOOT_UNITS`) that LAS GeoTIFF keys give the projected or
    the vertical coordinates, else None."""
    from laspy.vlrs.known import GeoKeyDirectoryVlr

    for vlr in vlrs:
        if isinstance(vlr, GeoKeyDirectoryVlr):
            for key in vlr.geo_keys:
                if key.id in (PROJ_LINEAR_UNITS_GEOKEY, VERTICAL_UNITS_GEOKEY) and (
                    key.tiff_tag_location == 0 and key.value_offset in FOOT_UNITS
                ):
                    return FOOT_UNITS[key.value_offset]
    return None


def all_vlrs(header: Any) -> list[Any]:
    """The VLRs and EVLRs of a LAS header (laspy)."""
    return [*header.vlrs, *(header.evlrs or [])]


def check_projected_crs(crs_wkt: str | None, source: str | None, las_header: Any = None) -> None:
    """Refuse a cloud whose CRS is geographic (:func:`crs_is_geographic`: its x/y are degrees) or
    measures lengths in feet (:func:`crs_length_unit`, or the GeoTIFF unit keys of its LAS
    header's VLRs): every length macif measures (sections, DBH, heights) would be wrong. An
    InvalidInputError naming ``source``."""
    vlrs = all_vlrs(las_header) if las_header is not None else []
    if crs_is_geographic(crs_wkt):
        raise InvalidInputError(
            f"{source or 'cloud'}: coordinates are in a geographic CRS (degrees); "
            "reproject the cloud to a projected metric CRS (e.g. UTM) first"
        )
    unit = crs_length_unit(crs_wkt) or geokey_length_unit(vlrs)
    if unit is not None:
        raise InvalidInputError(
            f"{source or 'cloud'}: its CRS gives coordinates in {unit[0]} ({unit[1]:.7g} m); "
            "macif measures in metres: reproject the cloud, heights included, to a metric CRS "
            "(e.g. UTM) first"
        )


def epsg_code(crs: str | None) -> int | None:
    """The EPSG code of a plain ``"EPSG:NNNN"`` string, else None.

    >>> epsg_code("EPSG:32633"), epsg_code('PROJCS["x"]')
    (32633, None)
    """
    match = _EPSG.search(crs or "")
    return int(match.group(1)) if match and not _KEYWORD.search(crs or "") else None


def geokey_vlr(code: int) -> Any:
    """A GeoTIFF GeoKeyDirectory VLR naming EPSG ``code`` (projected unless it is geographic)."""
    geographic = crs_is_geographic(f"EPSG:{code}")
    return geokey_directory([(GT_MODEL_TYPE_GEOKEY, 2 if geographic else 1),
                             (GEOGRAPHIC_TYPE_GEOKEY if geographic else PROJECTED_CS_TYPE_GEOKEY, code)])


def geokey_directory(keys: Iterable[tuple[int, int]]) -> Any:
    """A GeoTIFF GeoKeyDirectory VLR of ``(key id, value)`` pairs, each value in its key."""
    from laspy.vlrs.known import GeoKeyDirectoryVlr, GeoKeyEntryStruct

    keys = list(keys)
    vlr = GeoKeyDirectoryVlr()
    vlr.geo_keys = []
    for key_id, value in keys:
        entry = GeoKeyEntryStruct()
        entry.id, entry.tiff_tag_location, entry.count, entry.value_offset = key_id, 0, 1, value
        vlr.geo_keys.append(entry)
    vlr.geo_keys_header.number_of_keys = len(keys)
    return vlr


def crs_from_vlrs(vlrs: Iterable[Any]) -> str | None:
    """The CRS of LAS (E)VLRs: the OGC WKT record, else ``"EPSG:NNNN"`` from GeoTIFF keys.

    The projected key wins over the geographic one; codes outside 1024-32766 (user defined)
    are ignored. ``None`` when the file has no usable CRS.
    """
    from laspy.vlrs.known import GeoKeyDirectoryVlr, WktCoordinateSystemVlr

    vlrs = list(vlrs)
    for vlr in vlrs:
        if isinstance(vlr, WktCoordinateSystemVlr) and vlr.string.strip("\0 \n"):
            return str(vlr.string.strip("\0 \n"))
    codes = {}
    for vlr in vlrs:
        if isinstance(vlr, GeoKeyDirectoryVlr):
            for key in vlr.geo_keys:
                if key.tiff_tag_location == 0 and 1024 <= key.value_offset <= 32766:
                    codes[key.id] = key.value_offset
    for key_id in (PROJECTED_CS_TYPE_GEOKEY, GEOGRAPHIC_TYPE_GEOKEY):
        if key_id in codes:
            return f"EPSG:{codes[key_id]}"
    return None
