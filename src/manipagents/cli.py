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


# subcommands whose arguments live in modules that import torch and MuJoCo: (module, add, run, help)
_HEAVY = {
    "collect": ("manipagents.envs.collect", "add_collect_arguments", "run_collect",
                "collect a dataset with the scripted demonstrators"),
    "train": ("manipagents.trainers.cli", "add_train_arguments", "run_train",
              "train an agent on a dataset (config or preset, key=value overrides)"),
}


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The argument parser of the `manipagents` command.

    With `command` set to one subcommand, the other heavy subcommands (`collect`, `train`)
    are listed by name and help only, so that `manipagents --help` and `manipagents info`
    do not import torch and MuJoCo; None builds every subcommand in full.
    """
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

    for name, (module, add, run, help) in _HEAVY.items():
        subparser = sub.add_parser(name, help=help)
        if command is None or command == name:
            _mount(subparser, module, add, run)
    return parser


def _mount(parser: argparse.ArgumentParser, module: str, add: str, run: str) -> None:
    """Give `parser` the arguments and the action that live in `module`."""
    import importlib

    mod = importlib.import_module(module)
    getattr(mod, add)(parser)
    parser.set_defaults(func=getattr(mod, run))


def _command(argv: Sequence[str]) -> str:
    """The subcommand `argv` names (its first argument that is not an option), or "" for none."""
    return next((arg for arg in argv if not arg.startswith("-")), "")


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `manipagents` console script."""
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser(_command(argv)).parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
