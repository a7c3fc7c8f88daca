"""The `manipagents` command: `info`, `collect`, `convert` and `train`."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

import numpy as np

__all__ = ["main", "format_info"]


def format_info(source) -> str:
    """A human-readable summary of a dataset (what `manipagents info` prints)."""
    lines = [
        f"dataset     {source.root}",
        f"version     {source.codebase_version}",
        f"fps         {source.fps}",
        f"robot       {source.robot_type}",
        f"episodes    {source.num_episodes}",
        f"frames      {source.num_frames}",
        f"tasks       {len(source.tasks)}" + (f"  ({'; '.join(list(source.tasks.values())[:3])})" if source.tasks else ""),
        "",
        "features",
    ]
    width = max((len(n) for n in source.features), default=10)
    for name, feat in source.features.items():
        lines.append(f"  {name:<{width}}  {feat.dtype:<8} {tuple(feat.shape)}")
    lines += ["", "splits"]
    lines += [f"  {n:<12} {len(e)} episodes" for n, e in source.splits.items()] or ["  (none)"]
    lines += ["", "filter keys"]
    lines += [f"  {n:<12} {len(e)} episodes" for n, e in source.filter_keys.items()] or ["  (none)"]
    lines += ["", "stats (mean / std / min / max, first dims)"]
    with np.printoptions(precision=3, suppress=True, threshold=6, edgeitems=2):
        for name, entry in source.stats.items():
            if all(k in entry for k in ("mean", "std", "min", "max")):
                parts = " / ".join(str(np.asarray(entry[k]).ravel()) for k in ("mean", "std", "min", "max"))
                lines.append(f"  {name:<{width}}  {parts}")
    return "\n".join(lines)


def _info(args: argparse.Namespace) -> int:
    from manipagents.data import load_lerobot

    print(format_info(load_lerobot(args.path, cache_dir=args.cache_dir)))
    return 0


def _convert(args: argparse.Namespace) -> int:
    from manipagents.data import convert_robomimic

    out = convert_robomimic(args.input, args.output, image_mode=args.image_mode)
    print(f"wrote {out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the `manipagents` command."""
    parser = argparse.ArgumentParser(prog="manipagents", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    info = sub.add_parser("info", help="print a summary of a LeRobot dataset")
    info.add_argument("path", help="dataset folder (contains meta/info.json)")
    info.add_argument("--cache-dir", default=None, help="memmap cache folder")
    info.set_defaults(func=_info)

    convert = sub.add_parser("convert", help="convert another dataset format to LeRobot v3.0")
    convert_sub = convert.add_subparsers(dest="format", required=True)
    robomimic = convert_sub.add_parser("robomimic", help="robomimic hdf5 -> LeRobot v3.0")
    robomimic.add_argument("input", help="robomimic .hdf5 file")
    robomimic.add_argument("output", help="output dataset folder")
    robomimic.add_argument("--image-mode", choices=("video", "image"), default="video")
    robomimic.set_defaults(func=_convert)

    _mount(sub, "collect", "manipagents.envs.collect", "add_collect_arguments", "run_collect",
                  "collect a dataset with the scripted demonstrators")
    _mount(sub, "train", "manipagents.trainers.cli", "add_train_arguments", "run_train",
                  "train an agent on a dataset (config or preset, key=value overrides)")
    return parser


def _mount(sub, name: str, module: str, add: str, run: str, help: str) -> None:
    """Add subcommand `name` whose arguments and action live in `module`."""
    import importlib

    mod = importlib.import_module(module)
    parser = sub.add_parser(name, help=help)
    getattr(mod, add)(parser)
    parser.set_defaults(func=getattr(mod, run))


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `manipagents` console script."""
    args = build_parser().parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
