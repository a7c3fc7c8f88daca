"""`manipagents train CONFIG_OR_PRESET dataset=PATH env=Lift key=value ...`.

`CONFIG_OR_PRESET` is a preset name (`manipagents train --list-presets`) or a
`.json` / `.yaml` config file; `key=value` pairs override any config entry
(`train.num_epochs=200`, `algo.rnn.hidden_size=1000`, `eval.rollouts=20`, ...).
`--resume RUN_DIR` continues an interrupted run (overrides apply on top of its saved
config). Launch with `torchrun --nproc_per_node=N -m manipagents.cli train ...` to train
data-parallel.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

__all__ = ["add_train_arguments", "run_train", "resolve_config"]


def add_train_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the `train` sub-command's arguments to `parser`."""
    parser.description = __doc__
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument("config", nargs="?", help="preset name (e.g. bc_rnn/low_dim/ph) or config file (.json/.yaml)")
    parser.add_argument("overrides", nargs="*", help="key=value overrides, e.g. dataset=PATH env=Lift train.num_epochs=100")
    parser.add_argument("--resume", metavar="RUN", help="continue the run in this folder (or from this checkpoint file)")
    parser.add_argument("--list-presets", action="store_true", help="print the preset names and exit")
    parser.add_argument("--print-config", action="store_true", help="print the resolved config as JSON and exit")


def resolve_config(name: str, overrides: list[str]):
    """A preset or config file with `overrides` applied."""
    from .config import apply_overrides, load_config
    from .presets import get_preset

    path = Path(name)
    base = load_config(path) if path.suffix in (".json", ".yaml", ".yml") else get_preset(name)
    return apply_overrides(base, overrides)


def run_train(args: argparse.Namespace) -> int:
    """Run the `train` sub-command."""
    from .config import config_to_dict
    from .presets import preset_names

    if args.list_presets:
        print("\n".join(preset_names()))
        return 0
    overrides = list(args.overrides)
    if args.config is not None and "=" in args.config:
        overrides.insert(0, args.config)
        args.config = None
    from .config import ConfigError

    try:
        if args.resume:
            if args.config is not None:
                raise SystemExit("--resume continues a run with its saved config: give overrides only, not a config")
            resume_run(args.resume, overrides)
            return 0
        if args.config is None:
            raise SystemExit("give a preset or config file (manipagents train --list-presets), or --resume RUN")
        config = resolve_config(args.config, overrides)
        if args.print_config:
            print(json.dumps(config_to_dict(config), indent=2))
            return 0
        trainer_for(config.algorithm)[0](config)  # its report ends with the run folder and its outputs
    except ConfigError as error:  # bad values, or a setting this machine cannot run (bf16)
        raise SystemExit(f"manipagents train: {error}") from None
    return 0


def trainer_for(algorithm: str):
    """`(train, resume)` of the trainer that runs `algorithm`: online or offline."""
    from .algorithms import get_algorithm

    if get_algorithm(algorithm).online:
        from .online import resume_online, train_online

        return train_online, resume_online
    from .offline import resume, train

    return train, resume


def resume_run(run: str, overrides: list[str]) -> None:
    """Continue the run in `run` with the trainer its saved config names."""
    from .checkpoint import load_checkpoint
    from .config import config_from_dict

    path = Path(run)
    checkpoint = path / "checkpoints" / "last.pt" if path.is_dir() else path
    algorithm = config_from_dict(load_checkpoint(checkpoint)["config"]).algorithm
    trainer_for(algorithm)[1](run, overrides=overrides)
