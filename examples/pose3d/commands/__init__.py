"""Sub-commands of ``python -m examples.pose3d``.

Each module defines ``HELP`` (a one-line summary), ``add_arguments(parser)`` and
``main(args) -> int``.
"""

COMMANDS = ("prepare", "train", "evaluate", "infer", "visualize", "compare", "ablate")
