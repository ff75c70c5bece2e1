"""Build or inspect graphkan's fused CPU kernels ahead of time.

``python -m graphkan.kernels build`` compiles the kernels that :class:`~graphkan.nn.KANLinear`
otherwise compiles on its first CPU call (30-60 s once per machine, cached by torch in
``TORCH_EXTENSIONS_DIR``), unless the ones built at install time
(``pip install --no-build-isolation``) match this torch; ``python -m graphkan.kernels
status`` says whether they are in use, where they come from, which vector instructions
they run on which CPU and, if they are not in use, why.
``scripts/setup-venv.sh`` builds them at install time (or runs the build), so a set-up
environment never pauses on first use.
"""

from __future__ import annotations

import argparse
import platform
import sys

import torch

from graphkan import _kernels

__all__ = ["available", "build", "cpu_model", "instruction_set", "origin", "unavailable_reason"]

available = _kernels.available
origin = _kernels.origin
unavailable_reason = _kernels.unavailable_reason
instruction_set = _kernels.instruction_set


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo`` on Linux, else :mod:`platform`'s word): speed
    and the last digits of float sums depend on it, so benchmarks and results record it."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as cpuinfo:
            for line in cpuinfo:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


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
            f"row loops on {_kernels.parallel_threads()} of {threads} torch threads; "
            f"{instruction_set()} vectors on {cpu_model()})"
        )
        return 0
    print(
        f"graphkan kernels: unavailable ({unavailable_reason()}); the torch implementation is used",
        file=sys.stderr,
    )
    return 1 if args.command == "build" else 0


if __name__ == "__main__":
    sys.exit(main())
