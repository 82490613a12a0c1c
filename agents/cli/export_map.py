"""``cans export-map``: a saved map as a mesh other tools open (PLY: MeshLab, Open3D)."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``export-map`` command."""
    p = sub.add_parser(
        "export-map",
        help="write a run's map as a PLY mesh (ellipsoids meshed, prisms as boxes)",
    )
    p.add_argument("map", metavar="RUN_DIR|MAP", help="a run folder, map.sqlite or map.json")
    p.add_argument("--out", required=True, metavar="FILE.ply", help="output mesh")
    p.add_argument("--format", choices=("ply",), default="ply", help="default: ply")
    p.add_argument(
        "--rings",
        type=int,
        default=8,
        metavar="N",
        help="latitude bands of an ellipsoid mesh (segments: 2N)",
    )
    p.set_defaults(func=_export_map)


def _export_map(args: argparse.Namespace) -> int:
    from cans.config import InputError
    from cans.kvdb.ply import load_map_features, write_ply

    if args.rings < 2:
        raise InputError(f"--rings: expected at least 2, got {args.rings}")
    ids, feats = load_map_features(args.map)
    nv, nf = write_ply(args.out, feats, ids, rings=args.rings, segments=2 * args.rings)
    kinds = [f.kind for f in feats]
    print(
        f"wrote {args.out}: {kinds.count('ellipsoid')} ellipsoids, {kinds.count('prism')} prisms "
        f"({nv} vertices, {nf} triangles)"
    )
    return 0
