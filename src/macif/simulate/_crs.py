"""WKT (OGC WKT1, as GDAL writes it) of the projected CRSs synthetic plots use; no pyproj needed."""

from __future__ import annotations

from ..errors import InvalidInputError

_UTM30N_PROJECTION = (
    'PROJECTION["Transverse_Mercator"],PARAMETER["latitude_of_origin",0],'
    'PARAMETER["central_meridian",-3],PARAMETER["scale_factor",0.9996],'
    'PARAMETER["false_easting",500000],PARAMETER["false_northing",0],'
    'UNIT["metre",1,AUTHORITY["EPSG","9001"]],AXIS["Easting",EAST],AXIS["Northing",NORTH]'
)
_DEGREE = 'UNIT["degree",0.0174532925199433,AUTHORITY["EPSG","9122"]]'
_GREENWICH = 'PRIMEM["Greenwich",0,AUTHORITY["EPSG","8901"]]'

#: EPSG:25830, ETRS89 / UTM zone 30N (Spain, the MACiF paper's plot).
WKT_EPSG_25830 = (
    'PROJCS["ETRS89 / UTM zone 30N",GEOGCS["ETRS89",'
    'DATUM["European_Terrestrial_Reference_System_1989",'
    'SPHEROID["GRS 1980",6378137,298.257222101,AUTHORITY["EPSG","7019"]],'
    f'TOWGS84[0,0,0,0,0,0,0],AUTHORITY["EPSG","6258"]],{_GREENWICH},{_DEGREE},'
    f'AUTHORITY["EPSG","4258"]],{_UTM30N_PROJECTION},AUTHORITY["EPSG","25830"]]'
)
#: EPSG:32630, WGS 84 / UTM zone 30N.
WKT_EPSG_32630 = (
    'PROJCS["WGS 84 / UTM zone 30N",GEOGCS["WGS 84",DATUM["WGS_1984",'
    'SPHEROID["WGS 84",6378137,298.257223563,AUTHORITY["EPSG","7030"]],'
    f'AUTHORITY["EPSG","6326"]],{_GREENWICH},{_DEGREE},AUTHORITY["EPSG","4326"]],'
    f'{_UTM30N_PROJECTION},AUTHORITY["EPSG","32630"]]'
)
_WKT = {25830: WKT_EPSG_25830, 32630: WKT_EPSG_32630}


def crs_wkt(epsg: int) -> str:
    """WKT of a supported EPSG code (25830 or 32630).

    >>> crs_wkt(25830).startswith('PROJCS["ETRS89 / UTM zone 30N"')
    True
    """
    try:
        return _WKT[int(epsg)]
    except KeyError:
        raise InvalidInputError(
            f"crs_epsg must be one of {', '.join(map(str, _WKT))} (no pyproj), got {epsg!r}"
        ) from None
