"""``cans eval``: ATE / RPE of an estimated trajectory against ground truth.

``--gt`` is a TUM trajectory file, a TUM folder (its ``groundtruth.txt`` or, for the keyframe
layout, ``truth_cam_poses.txt``), or a source string: ``tum:PATH``, ``synthetic[:SEED]`` (the
generator's camera path at the run's frame times, under the ``--config``/``--set`` settings) or
``mat:FILE`` (the poses stored in the file). An OpenNI recording or device has no ground truth
and is refused with a message saying so. ``--est`` is a trajectory file or a run folder (its
``trajectory.tum``).
"""

from __future__ import annotations

import argparse
import json


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``eval`` command."""
    from cans.agents.cli import add_config_options

    p = sub.add_parser("eval", help="ATE and RPE of a trajectory against ground truth")
    p.add_argument(
        "--gt",
        required=True,
        metavar="GT",
        help="ground truth: a TUM file or folder, tum:PATH, synthetic[:SEED] or mat:FILE",
    )
    p.add_argument(
        "--est", required=True, metavar="EST", help="estimate: DIR/trajectory.tum or the run DIR"
    )
    p.add_argument("--plot", metavar="FILE.png", help="save trajectories and error over time")
    p.add_argument("--max-dt", type=float, default=0.02, help="association tolerance, seconds")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    add_config_options(p)
    p.set_defaults(func=_eval)


#: Ground-truth files of a TUM folder, in order of preference.
_GT_FILES = ("groundtruth.txt", "truth_cam_poses.txt")
_NO_GT = (
    "--gt {spec!r}: {what} has no ground truth, so a run over it cannot be evaluated; give a "
    "TUM trajectory file, a TUM folder, synthetic[:SEED] or a mat:FILE with poses"
)


def _ground_truth(spec: str, est, args: argparse.Namespace):
    """The ``--gt`` trajectory (module docstring); ``est`` sets the synthetic frame count."""
    from pathlib import Path

    import numpy as np
    from scipy.spatial.transform import Rotation

    from cans.config import DataError
    from cans.slam.evaluation import Trajectory, read_tum_trajectory

    p = Path(spec)
    scheme, sep, arg = spec.partition(":")
    scheme = scheme.lower()
    if p.is_file():
        if p.suffix.lower() == ".oni":
            raise DataError(_NO_GT.format(spec=spec, what="an OpenNI recording"))
        return read_tum_trajectory(p)
    if p.is_dir() or (scheme == "tum" and sep):
        folder = p if p.is_dir() else Path(arg)
        if not folder.is_dir():
            raise DataError(f"--gt {spec!r}: the folder {str(folder)!r} does not exist")
        for name in _GT_FILES:
            if (folder / name).is_file():
                return read_tum_trajectory(folder / name)
        raise DataError(
            f"--gt {spec!r}: no {' or '.join(_GT_FILES)} in {str(folder)!r}; this source has "
            "no ground truth, so a run over it cannot be evaluated"
        )
    if scheme in ("oni", "openni"):
        raise DataError(_NO_GT.format(spec=spec, what="an OpenNI source"))
    if scheme in ("synthetic", "mat"):
        from cans.agents.cli import config_from_args
        from cans.imaging.sources import parse_src

        src_spec = parse_src(spec)
        cfg = config_from_args(args)
        if scheme == "synthetic":
            from cans.imaging.sources.synthetic import SyntheticSource

            rate = cfg.imaging.sources.synthetic.rate_hz
            n = int(np.floor(float(est.stamps_s.max()) * rate + 0.5)) + 1
            if not 1 <= n <= 1_000_000:
                raise DataError(
                    f"--gt {spec!r}: the estimate's times ({est.stamps_s.max():.6g} s) are not "
                    "those of a synthetic run"
                )
            poses, stamps = SyntheticSource(int(src_spec.arg), cfg, frames=n).trajectory()
        else:
            from cans.imaging.sources import open_source

            with open_source(spec, cfg) as src:
                got = [
                    (f.stamp_s, f.T_world_camera_gt) for f in src if f.T_world_camera_gt is not None
                ]
            if not got:
                raise DataError(_NO_GT.format(spec=spec, what="this .mat file (no poses)"))
            stamps = np.array([g[0] for g in got])
            poses = np.array([g[1] for g in got])
        quat = Rotation.from_matrix(poses[:, :3, :3]).as_quat()
        return Trajectory(stamps, poses[:, :3, 3], quat)
    raise DataError(
        f"--gt {spec!r} does not exist; eval needs a ground-truth trajectory "
        "(a source without ground truth cannot be evaluated)"
    )


def _eval(args: argparse.Namespace) -> int:
    from pathlib import Path

    from cans.slam.evaluation import evaluate_trajectories, plot_evaluation, read_tum_trajectory

    est_path = Path(args.est)
    if est_path.is_dir():
        est_path = est_path / "trajectory.tum"
    est = read_tum_trajectory(est_path)
    gt = _ground_truth(args.gt, est, args)
    res = evaluate_trajectories(gt, est, max_dt_s=args.max_dt)
    if args.plot:
        plot_evaluation(gt, est, args.plot, max_dt_s=args.max_dt)
    d = {k: (round(v, 6) if isinstance(v, float) else v) for k, v in res.to_dict().items()}
    if args.json:
        print(json.dumps(d, sort_keys=True))
    else:
        print(
            f"pairs {res.pairs}  ATE RMSE {res.ate_rmse_m * 100:.2f} cm  "
            f"rotation RMSE {res.rotation_rmse_deg:.2f} deg  "
            f"RPE {res.rpe_trans_rmse_m * 100:.2f} cm / {res.rpe_rot_rmse_deg:.2f} deg per frame"
        )
    return 0
