"""Sphinx configuration for the graphkan documentation.

The site builds offline: markdown pages through myst-parser, the API reference through
autodoc + napoleon (Google-style docstrings), the built-in alabaster theme, and MathJax,
which only the reader's browser loads. Build strictly with
``sphinx-build -W --keep-going -b html docs docs/_build/html``.
"""

from __future__ import annotations

import sys
from importlib import metadata
from pathlib import Path

# Import the library from this checkout, installed or not.
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

project = "graphkan"
author = "graphkan developers"
copyright = "2026, graphkan developers"  # noqa: A001 (Sphinx's name)
try:
    release = metadata.version("graphkan")
except metadata.PackageNotFoundError:
    release = "0.1.0"
version = release

extensions = [
    "myst_parser",
    "sphinx.ext.autodoc",
    "sphinx.ext.napoleon",
    "sphinx.ext.mathjax",
    "sphinx.ext.viewcode",
]

source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
root_doc = "index"
exclude_patterns = ["_build", "Thumbs.db", ".DS_Store"]

# -- markdown -----------------------------------------------------------------------------
myst_enable_extensions = ["dollarmath", "amsmath", "colon_fence", "deflist"]
# Let pages link to sections of other pages: [text](installation.md#extras).
myst_heading_anchors = 3

# -- API reference -------------------------------------------------------------------------
autodoc_member_order = "bysource"
autodoc_typehints = "signature"
autodoc_class_signature = "mixed"
napoleon_google_docstring = True
napoleon_numpy_docstring = False
napoleon_use_rtype = False
# The layers follow PyG's house style, whose docstrings carry a "Shapes:" section.
napoleon_custom_sections = ["Shapes"]

# The PoseKAN and benchmark pages are written alongside the example and benchmarks; the
# index picks them up by glob, and a glob that matches nothing (a checkout without them)
# is not an error. Every other warning stays one.
suppress_warnings = ["toc.empty_glob"]

# -- HTML ----------------------------------------------------------------------------------
html_theme = "alabaster"
html_static_path = ["_static"]
html_title = f"graphkan {release}"
html_theme_options = {
    "description": "Graph Kolmogorov-Arnold layers for PyTorch Geometric",
    "fixed_sidebar": True,
    "page_width": "1100px",
    "sidebar_width": "240px",
}
