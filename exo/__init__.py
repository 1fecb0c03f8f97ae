"""The `exo` command line and the supervisor: the one layer that knows every part of the system."""

import sys as _sys

# `exo ...` (the console script), or `python -m exo ...`, where argv[0] is "-m" while the package loads.
if _sys.argv and (_sys.argv[0] == "-m" or _sys.argv[0].endswith(("exo", "__main__.py"))):
    from exo.urgent import priority_of as _priority_of
    from exo.urgent import run_ahead as _run_ahead

    if (_priority := _priority_of(_sys.argv[1:])) is not None:
        _run_ahead(_priority)  # before the imports: see exo/urgent.py
