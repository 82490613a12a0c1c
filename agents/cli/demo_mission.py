"""``cans demo --mission [FILE]``: the closed loop in the synthetic room, with a top view.

It runs the lockstep runtime with the mission agent on the active synthetic camera
(:class:`~cans.imaging.sources.synthetic.active.ActiveSource`; default mission: the bench's
explore-then-return, :func:`cans.agents.bench.mission.default_mission` is *not* imported —
the same text is built here) and saves ``mission_topview.png``: the true path of the camera,
the planned segments it was given, the map's ellipsoids and prisms (moved into the scene by the
known start pose), the true objects, and the collisions; ``mission_demo.json`` sums it up.
Areas of interest appear when the store has them (issue 16 item 2).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from cans.config import CansConfig

__all__ = ["DEFAULT_MISSION", "plot_topview", "run_mission_demo"]

#: The demo's mission (run world of the default start: scene (-2, 0, 1.25) facing +x).
DEFAULT_MISSION = """
[mission]
bounds_lo_m = [-1.0, -3.0, -1.25]
bounds_hi_m = [5.0, 3.0, 1.75]
[active]
duration_s = 90.0
[[task]]
type = "explore"
box_lo_m = [-0.5, -2.5, -1.25]
box_hi_m = [4.5, 2.5, 1.75]
coverage = 0.95
time_limit_s = 65.0
[[task]]
type = "return"
"""


def plot_topview(out: Path, src, map_doc: dict, summary: dict) -> None:
    """Save ``out/mission_topview.png`` of a finished closed-loop run on ``src`` (an
    :class:`~cans.imaging.sources.synthetic.active.ActiveSource`)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Ellipse, Rectangle
    from scipy.spatial.transform import Rotation

    fig, ax = plt.subplots(figsize=(8, 8))
    sc = src.scene
    lo, hi = sc.room_lo_m, sc.room_hi_m
    ax.add_patch(Rectangle(lo[:2], hi[0] - lo[0], hi[1] - lo[1], fill=False, color="k"))
    for f in map_doc["features"]:
        c = src.path.to_scene(np.array([f["centroid"]]))[0]
        R = src.path.R_scene_run @ Rotation.from_quat(f["quat_xyzw"]).as_matrix()
        ang = np.degrees(np.arctan2(R[1, 0], R[0, 0]))
        a = np.abs(f["axes"])
        if f["kind"] == "ellipsoid":
            ax.add_patch(Ellipse(c[:2], 2 * a[0], 2 * a[1], angle=ang, alpha=0.5,
                                 color="tab:orange"))  # fmt: skip
        elif f["kind"] == "prism":
            ax.plot(*c[:2], ".", color="tab:gray", ms=2, alpha=0.5)
        elif f["kind"] == "area":
            ax.plot(*c[:2], "s", color="tab:green", ms=5, alpha=0.7)
    for o in sc.objects:
        ax.add_patch(Ellipse(o.centre_m[:2], 2 * o.axes_m.max(), 2 * o.axes_m.max(),
                             fill=False, color="k", lw=0.8))  # fmt: skip
    for _, seg in src.path.plans:
        ax.plot(seg[:, 0], seg[:, 1], "-", color="tab:blue", lw=0.6, alpha=0.35)
    P = np.array(src.positions)
    ax.plot(P[:, 0], P[:, 1], "r-", lw=1.5, label="true camera path")
    ax.plot(*P[0, :2], "go", ms=8, label="start / home")
    ax.plot(*P[-1, :2], "rs", ms=6, label="end")
    for c in src.collisions:
        ax.plot(*c["position_m"][:2], "kx", ms=8)
    ax.plot([], [], "-", color="tab:blue", label="planned segments")
    ax.plot([], [], "o", color="tab:orange", label="map ellipsoids")
    ax.plot([], [], ".", color="tab:gray", label="map prisms (centroids)")
    ax.set_xlim(lo[0] - 0.1, hi[0] + 0.1)
    ax.set_ylim(lo[1] - 0.1, hi[1] + 0.1)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, scene)")
    ax.set_ylabel("y (m, scene)")
    st = summary.get("mission", {}).get("status", {})
    ax.set_title(
        f"mission: {st.get('state')}; collisions {summary['active']['collisions']}; "
        f"{summary['active']['distance_m']:.1f} m travelled"
    )
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "mission_topview.png", dpi=100)
    plt.close(fig)


def run_mission_demo(
    out_dir: str | Path,
    *,
    seed: int = 0,
    mission: Any = None,
    config: CansConfig | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Run the closed loop, plot the top view (module docstring); returns the summary."""
    from cans.agents.runtime.lockstep import run_lockstep
    from cans.config.mission import parse_mission
    from cans.imaging.sources.synthetic.active import ActiveSource

    cfg = config or CansConfig()
    mf = mission if mission is not None else parse_mission(DEFAULT_MISSION, "demo mission")
    out = Path(out_dir)
    src = ActiveSource(seed, cfg, active=mf.active, robot_radius_m=mf.robot.radius_m)
    summary = run_lockstep(src, out, cfg, force=True, progress=progress, mission=mf)
    map_doc = json.loads((out / "map.json").read_text())
    plot_topview(out, src, map_doc, summary)
    st = summary["mission"].get("status", {})
    home = np.array(mf.active.start_m)
    res = {
        "frames": summary["frames"],
        "fps": summary["fps"],
        "mission_state": st.get("state"),
        "mission_reason": st.get("reason"),
        "tasks": [{k: t[k] for k in ("type", "state", "reason")} for t in st.get("tasks", [])],
        "collisions": summary["active"]["collisions"],
        "distance_m": summary["active"]["distance_m"],
        "return_error_m": round(float(np.linalg.norm(src.positions[-1] - home)), 4),
        "plans": summary["mission"].get("plans"),
        "map_features": summary["features"],
        "figures": ["mission_topview.png"],
    }
    (out / "mission_demo.json").write_text(json.dumps(res, indent=1, sort_keys=True) + "\n")
    return res
