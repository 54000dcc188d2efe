"""Coordinate reference systems: is a CRS geographic (degrees), and the CRS of LAS VLRs."""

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


def check_projected_crs(crs_wkt: str | None, source: str | None) -> None:
    """Refuse a cloud whose CRS is geographic (:func:`crs_is_geographic`): its x/y are degrees,
    and every length macif measures would be wrong. An InvalidInputError naming ``source``."""
    if crs_is_geographic(crs_wkt):
        raise InvalidInputError(
            f"{source or 'cloud'}: coordinates are in a geographic CRS (degrees); "
            "reproject the cloud to a projected metric CRS (e.g. UTM) first"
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
    from laspy.vlrs.known import GeoKeyDirectoryVlr, GeoKeyEntryStruct

    geographic = crs_is_geographic(f"EPSG:{code}")
    keys = [(GT_MODEL_TYPE_GEOKEY, 2 if geographic else 1),
            (GEOGRAPHIC_TYPE_GEOKEY if geographic else PROJECTED_CS_TYPE_GEOKEY, code)]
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
