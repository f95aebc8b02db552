"""`python -m madri_core <subcommand>`."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from . import paths


def _simulate(args) -> int:
    from .sim.dataset import Options, generate_dataset

    opts = Options(profile=args.profile, seed=args.seed, bag_format=args.bag_format, width=args.width,
                   height=args.height, sg_miss_rate=args.sg_miss_rate, sg_false_rate=args.sg_false_rate,
                   sg_score_jitter=args.sg_score_jitter, workers=args.workers)
    out = Path(args.out) if args.out else paths.sim_dataset(args.profile, args.seed)
    try:
        stats = generate_dataset(out, opts, force=args.force, progress=not args.quiet)
    except (ValueError, FileExistsError) as e:
        print(f"madri simulate: error: {e}", file=sys.stderr)
        return 2
    per = stats["episode_s"]
    mean = sum(per.values()) / len(per) if per else float("nan")
    print(f"{out}: {stats['episodes']} episodes ({stats['generated']} generated, {stats['workers']} workers) "
          f"in {stats['total_s']:.1f} s; {mean:.2f} s per episode")
    return 0


def _overview(args) -> int:
    from .notebook import run_notebook

    data = Path(args.data) if args.data else paths.sim_dataset("default")
    if not (data / "manifest.csv").exists():
        print(f"madri overview: error: {data} holds no manifest.csv; run `python -m madri_core simulate` first",
              file=sys.stderr)
        return 2
    out = run_notebook("00_simulated_dataset.ipynb", args.name, {"data_dir": str(data.resolve())})
    print(f"executed notebook: {out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m madri_core", description=__doc__.strip() + " MADRI experiment suite.")
    sub = p.add_subparsers(dest="command", required=True, metavar="SUBCOMMAND")
    s = sub.add_parser("simulate", help="generate the simulated handover dataset (PyBullet, Franka Panda)",
                       description="Generate the simulated handover dataset in the layout of real recordings.")
    s.add_argument("--profile", default="default", choices=["default", "smoke"],
                   help="default: 6 participants x 12 trials, 17 failures; smoke: 8 short episodes for tests")
    s.add_argument("--out", help="dataset folder (default: data/sim_<profile>_seed<seed>)")
    s.add_argument("--seed", type=int, default=0, help="the same seed gives the same dataset")
    s.add_argument("--bag-format", default="ros2", choices=["ros2", "ros1"], help="ROS 2 (sqlite3) or ROS 1 .bag")
    s.add_argument("--width", type=int, help="video width in pixels (profile default: 192, smoke 96)")
    s.add_argument("--height", type=int, help="video height in pixels (profile default: 144, smoke 72)")
    s.add_argument("--sg-miss-rate", type=float, default=0.15, help="noisy scene graph: P(true relation missed)")
    s.add_argument("--sg-false-rate", type=float, default=0.5, help="noisy scene graph: false relations per frame")
    s.add_argument("--sg-score-jitter", type=float, default=0.1, help="noisy scene graph: score std around 0.8")
    s.add_argument("--workers", type=int, help="processes (default: one per core)")
    s.add_argument("--force", action="store_true", help="replace an existing dataset")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(func=_simulate)
    o = sub.add_parser("overview", help="execute notebooks/00_simulated_dataset.ipynb on a dataset",
                       description="Execute the dataset overview notebook through papermill into results/<name>/.")
    o.add_argument("--data", help="dataset folder (default: the default simulated dataset)")
    o.add_argument("--name", default="default", help="run name: the notebook goes to results/<name>/")
    o.set_defaults(func=_overview)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)
