"""Map database settings (thesis chapter IV; uncertainties from Table V.1)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from cans.config.base import Section
from cans.config.metrics import AREA_CLASS, AXES, CENTROID, COLOUR, QUAT_XYZW, STORE_DEFAULT

__all__ = ["KvdbConfig"]


def _default_uncertainty() -> dict[str, float]:
    # Table V.1 "Data Management": centroid 0.1, axis magnitude 0.25, quaternion element 2,
    # RGB 130, GIS 130 (the latter also applied to L u v).
    out = {m: 0.1 for m in CENTROID}
    out.update({m: 0.25 for m in AXES})
    out.update({m: 2.0 for m in QUAT_XYZW})
    out.update({m: 130.0 for m in COLOUR})
    # a class code is exact: a search range of +-0.2 never reaches the next code (association
    # and the collapse also require equal codes, whatever the range)
    out[AREA_CLASS] = 0.2
    return out


class KvdbConfig(Section):
    """The k-vector store."""

    metrics: list[str] = Field(
        # the GIS metrics of Table III.4 are stored, fused and searchable like the others;
        # their database uncertainty (gis_uncertainty, Table V.1: 130) leaves association as
        # without them (docs/slam.md)
        default_factory=lambda: list(STORE_DEFAULT),
        min_length=1,
        description="Metric columns of the Object Set table, in order (a GIS metric here must "
        "be one of imaging.gis_metrics, or every feature lacks it)",
    )
    uncertainty: dict[str, float] = Field(
        default_factory=_default_uncertainty,
        description="Database uncertainty per metric (Table V.1); GIS metrics default to gis_uncertainty",
    )
    gis_uncertainty: float = Field(130.0, gt=0, description="Uncertainty of any GIS metric")
    weights: dict[str, float] = Field(
        default_factory=dict,
        description="Metric weights of the search range and trim (missing metrics weigh 1)",
    )
    allowance_threshold: float = Field(
        0.1, ge=0, le=1, description="A_THRESH of eq. 4.14: rebuild a metric once A exceeds it"
    )
    zeta: float = Field(
        1e-9, gt=0, description="Small zeta of eqs. 4.12-4.13, relative to the value range"
    )
    nd_metrics: list[str] = Field(
        default_factory=lambda: ["x", "y", "z"],
        description="Metrics of the N-D k-vector (the spatial ones)",
    )
    area_max_angle_deg: float = Field(
        15.0,
        gt=0,
        lt=90,
        description="Areas of interest are parts of one surface (associated, fused) only when "
        "their normals agree within this angle, degrees",
    )
    area_max_offset_m: float = Field(
        0.05,
        gt=0,
        description="... and each centroid lies within this distance of the other's plane, metres "
        "(and their rectangles overlap in the plane)",
    )
    area_merge_gap_m: float = Field(
        0.5,
        ge=0,
        description="Map upkeep merges two stored areas of one class and plane also when their "
        "rectangles are up to this far apart (parts of a surface split by something in front "
        "of it), metres",
    )
    commit_every_cycle: bool = Field(True, description="Commit to SQLite every dbutil cycle")
    nd_load: float = Field(
        1.0, gt=0, le=64, description="Target rows per cell of the N-D k-vector (rows/cell)"
    )
    float32_keys: bool = Field(
        True,
        description="Index keys as float32 (half the index memory; results stay exact by a float64 check)",
    )
    build_threads: int = Field(
        1,
        ge=0,
        le=64,
        description="Threads of a full static build, one index per thread (0: one per CPU; stores under 50000 rows build serially)",
    )
    scan_work: int = Field(
        0,
        ge=0,
        description="A search of q boxes over a table of n rows scans the table directly (no index) when n * q <= scan_work (row checks; 0: always the index; a scan wins below about 400 rows, by at most 2 us, see docs/kvdb.md)",
    )
    search_sigma: float = Field(
        1.0,
        gt=0,
        description="Half width of a search range in combined standard deviations (define search range)",
    )
    sqlite_synchronous: Literal["OFF", "NORMAL", "FULL"] = Field(
        "NORMAL",
        description="SQLite synchronous pragma; NORMAL in WAL mode survives a process crash",
    )
