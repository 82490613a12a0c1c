"""The names of the store's metrics: one owner for the columns every package reads and writes.

A feature in the map (:mod:`cans.kvdb`), on the bus (:mod:`cans.agents.runtime.messages`), in
``map.json`` and ``map.sqlite`` is described by these metrics (DESIGN.md "The store"): its
centroid in the world (m), its semi-axes or half extents (m), its orientation as a unit
quaternion in TUM order, its colour means (0..255 levels) and the GIS metric means of the
imaging configuration (:attr:`cans.config.imaging.ImagingConfig.gis_metrics`).
"""

from __future__ import annotations

__all__ = [
    "AREA_CLASS",
    "AREA_CLASSES",
    "AXES",
    "CENTROID",
    "COLOUR",
    "GEOMETRY",
    "GIS",
    "LUV",
    "QUAT_XYZW",
    "RGB",
    "STORE_DEFAULT",
]

#: Centroid in the world frame, metres.
CENTROID: tuple[str, ...] = ("x", "y", "z")
#: Semi-axes of an ellipsoid or half extents of a prism, metres, in the feature's own frame.
AXES: tuple[str, ...] = ("a", "b", "c")
#: Orientation of the feature's frame in the world, unit quaternion, scalar last.
QUAT_XYZW: tuple[str, ...] = ("qx", "qy", "qz", "qw")
#: Every geometric metric, in store order.
GEOMETRY: tuple[str, ...] = CENTROID + AXES + QUAT_XYZW
#: Colour means, 0..255 levels.
RGB: tuple[str, ...] = ("R", "G", "B")
#: CIE-Luv means, 0..255 levels (docs/imaging.md).
LUV: tuple[str, ...] = ("L", "u", "v")
#: Every colour metric, in store order.
COLOUR: tuple[str, ...] = RGB + LUV
#: The GIS metrics of Table III.4 (the default ``imaging.gis_metrics``), dimensionless or 1/m.
GIS: tuple[str, ...] = (
    "slope_azimuth_divergence",
    "slope_azimuth_convergence",
    "slope_azimuth_homogeneity",
    "surface_roughness",
)
#: The class of an area of interest as a code: the index of its name in
#: ``imaging.areas.classes`` (-1 for ellipsoids and prisms, which have none).
AREA_CLASS = "area_class"
#: The default area classes (``imaging.areas.classes``; issue 16 item 2).
AREA_CLASSES: tuple[str, ...] = ("flat", "rough", "steep", "edge")
#: The store's columns by default (:attr:`cans.config.kvdb.KvdbConfig.metrics`).
STORE_DEFAULT: tuple[str, ...] = GEOMETRY + COLOUR + GIS + (AREA_CLASS,)
