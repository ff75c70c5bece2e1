"""``train``: fit PoseKAN (the paper's recipe by default) into its own run folder."""

from __future__ import annotations

import argparse

from examples.pose3d.config import (
    PRESETS,
    add_config_arguments,
    overrides_from_args,
    resolve_config,
)

HELP = "Train PoseKAN (paper recipe by default; --preset quick for the main-job budget)."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--preset",
        choices=sorted(PRESETS),
        default="paper",
        help="starting point of the config: 'paper' = the published settings, "
        "'quick' = the README main-job budget",
    )
    parser.add_argument(
        "--config",
        metavar="FILE",
        default=None,
        help="JSON or TOML file with config keys (applied after the preset, "
        "before command-line options)",
    )
    parser.add_argument(
        "--resume",
        metavar="RUN",
        default=None,
        help="continue the run in this folder (or from this last.pt) exactly "
        "where its last checkpoint left off",
    )
    parser.add_argument(
        "--print-config", action="store_true", help="print the resolved config as JSON and exit"
    )
    add_config_arguments(parser)


def main(args: argparse.Namespace) -> int:
    import json

    from examples.pose3d.trainer import resume_config, train

    overrides = overrides_from_args(args)
    if args.resume:
        config = resume_config(args.resume, overrides)
    else:
        config = resolve_config(args.preset, args.config, overrides)
    if args.print_config:
        print(json.dumps(config.to_dict(), indent=2))
        return 0
    train(config, resume=args.resume)
    return 0
