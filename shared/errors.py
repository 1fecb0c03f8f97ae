"""The one base of the project's own errors.

Every error exo-hlc raises on purpose (a bad file, a refused command, a model that cannot load, a
malformed frame) derives from `ExoError`, beside the built-in class that says what kind it is
(`ValueError`, `RuntimeError`, ...): `except ExoError` tells ours from a bug, and the built-in base
keeps every existing `except ValueError` meaning what it meant.
"""

from __future__ import annotations


class ExoError(Exception):
    """An error of exo-hlc's own making (never a bug in it)."""
