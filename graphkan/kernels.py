"""Build or inspect graphkan's fused CPU kernels ahead of time.

``python -m graphkan.kernels build`` compiles the kernels that :class:`~graphkan.nn.KANLinear`
otherwise compiles on its first CPU call (30-60 s once per machine, cached by torch in
``TORCH_EXTENSIONS_DIR``), unless the ones built at install time
(``pip install --no-build-isolation``) match this torch; ``python -m graphkan.kernels
status`` says whether they are in use, where they come from and, if not, why.
``scripts/setup-venv.sh`` builds them at install time (or runs the build), so a set-up
environment never pauses on first use.
"""

from __future__ import annotations

import argparse
import sys

import torch

from graphkan import _kernels

__all__ = ["available", "build", "origin", "unavailable_reason"]

available = _kernels.available
origin = _kernels.origin
unavailable_reason = _kernels.unavailable_reason


def build() -> bool:
    """Compile the kernels now (nothing to do when the cache is current). Returns whether
    they are available; when not, :func:`unavailable_reason` says why and graphkan uses
    its torch implementation."""
    return _kernels.available()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m graphkan.kernels", description=__doc__.splitlines()[0]
    )
    parser.add_argument(
        "command",
        choices=("build", "status"),
        help="build: compile the kernels now (exit 1 if they cannot be built); "
        "status: print whether they are available",
    )
    args = parser.parse_args(argv)
    ok = build()
    if ok:
        where = {"prebuilt": "built at install time", "jit": "compiled on first use"}[origin()]
        threads = torch.get_num_threads()
        print(
            f"graphkan kernels: available (fused C++ CPU kernels, {where}: {origin()}; "
            f"row loops on {_kernels.parallel_threads()} of {threads} torch threads)"
        )
        return 0
    print(
        f"graphkan kernels: unavailable ({unavailable_reason()}); the torch implementation is used",
        file=sys.stderr,
    )
    return 1 if args.command == "build" else 0


if __name__ == "__main__":
    sys.exit(main())
