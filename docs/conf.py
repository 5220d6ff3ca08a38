"""Sphinx configuration of the ocbf_gym docs.

Build (strict, as CI does)::

    python -m sphinx -W --keep-going -b html docs docs/_build/html
"""

from __future__ import annotations

import importlib.util
import os
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE / "_ext"))
sys.path.insert(0, str(HERE.parent))  # autodoc documents this checkout's package
os.environ.setdefault("MPLBACKEND", "Agg")

import ocbf_gym  # noqa: E402

project = "ocbf_gym"
author = "ocbf_gym developers"
copyright = "ocbf_gym developers"
release = ocbf_gym.__version__
version = release

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.napoleon",
    "sphinx.ext.mathjax",
    "sphinx.ext.viewcode",
    "myst_parser",
    "ocbf_api",  # docs/_ext/ocbf_api.py: one canonical entry per object
    "ocbf_docstrings",  # docs/_ext/ocbf_docstrings.py: plain-text maths in docstrings
]

source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
root_doc = "index"
# Markdown files that other pages include (generated result files) are not pages themselves.
exclude_patterns = [
    "_build",
    "_ext",
    "reproduction/*",
    "Thumbs.db",
    ".DS_Store",
]

# Markdown (MyST)
myst_enable_extensions = ["colon_fence", "dollarmath", "deflist"]
myst_heading_anchors = 3

# autodoc + napoleon (the code's docstrings are Google style with Sphinx roles)
autodoc_member_order = "bysource"
autodoc_typehints = "signature"
autodoc_typehints_format = "short"
autodoc_preserve_defaults = True
autodoc_class_signature = "mixed"
autodoc_default_options = {"show-inheritance": True}
# Optional dependencies that are not installed are mocked, so that the API pages build with the
# ``docs`` extra alone (CI installs ``.[all]``: nothing is mocked there).
autodoc_mock_imports = [
    name
    for name in ("stable_baselines3", "torch", "ray", "matplotlib", "scipy", "tqdm")
    if importlib.util.find_spec(name) is None
]
napoleon_google_docstring = True
napoleon_numpy_docstring = False
napoleon_use_rtype = False
napoleon_attr_annotations = True
napoleon_use_ivar = True  # "Attributes:" as fields, not as separate (duplicate) attribute entries
add_module_names = False
python_use_unqualified_type_names = True
nitpicky = False

# HTML
html_theme = "furo"
html_title = f"ocbf_gym {release}"
html_static_path: list[str] = []
html_theme_options = {"navigation_with_keys": True}
