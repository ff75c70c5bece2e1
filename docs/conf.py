"""Sphinx configuration for the graphkan documentation.

The site builds offline: markdown pages through myst-parser, the API reference through
autodoc + napoleon (Google-style docstrings), the built-in alabaster theme, and MathJax,
which only the reader's browser loads. Build strictly with
``sphinx-build -W --keep-going -b html docs docs/_build/html``.
"""

from __future__ import annotations

import re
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
# A method without a docstring of its own is left out rather than shown with the generic
# text of torch.nn.Module.forward.
autodoc_inherit_docstrings = False
napoleon_google_docstring = True
napoleon_numpy_docstring = False
napoleon_use_rtype = False
# The layers follow PyG's house style, whose docstrings carry a "Shapes:" section.
napoleon_custom_sections = ["Shapes"]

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


# -- optional pages -------------------------------------------------------------------------
# The PoseKAN and benchmark pages are written alongside the example and the benchmarks; the
# index's toctree picks them up with these glob entries. Sphinx warns about a glob that
# matches nothing (and that warning cannot be suppressed by type), so an entry whose pages
# do not exist in this checkout is dropped from the index before it is parsed. Every
# warning stays an error.
OPTIONAL_GLOBS = ("pose3d*", "benchmarks*")


def _drop_empty_globs(app, docname: str, source: list[str]) -> None:
    if docname != root_doc:
        return
    srcdir = Path(app.srcdir)
    for pattern in OPTIONAL_GLOBS:
        if not any(next(srcdir.glob(pattern + suffix), None) for suffix in source_suffix):
            source[0] = re.sub(rf"^{re.escape(pattern)}[ \t]*\n", "", source[0], flags=re.M)


def setup(app):
    app.connect("source-read", _drop_empty_globs)
    return {"parallel_read_safe": True}
