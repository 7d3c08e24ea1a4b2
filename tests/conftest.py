"""Shared pytest setup.

Makes ``flightstack`` importable from a source checkout when the package is not installed (``pytest`` run from
the repository without ``pip install -e .``).
"""

import sys
from pathlib import Path

_REPO_ROOT = str(Path(__file__).resolve().parents[1])
if _REPO_ROOT not in sys.path:
    sys.path.insert(0, _REPO_ROOT)
