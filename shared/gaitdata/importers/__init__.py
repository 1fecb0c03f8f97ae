"""Importers: public gait datasets in their native formats -> the standard stride table.

Each importer is `import_<format>(path, progress=None) -> pd.DataFrame`; `progress` wraps the
iterable of files/trials (e.g. `tqdm`), so the CLI shows a progress bar without the importers
depending on a terminal. `FORMATS` maps the `exo data import FORMAT` names to them.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any, TypeVar

import numpy as np

from shared.gaitdata.table import N_SAMPLES

T = TypeVar("T")
Progress = Callable[[Iterable[T]], Iterable[T]] | None


def iterate(items: Iterable[T], progress: Progress, **_: Any) -> Iterable[T]:
    return progress(items) if progress is not None else items


def resample_cycle(curve: np.ndarray) -> np.ndarray:
    """A cycle sampled at n evenly spaced points from 0 to 100 % -> 101 samples (linear)."""
    curve = np.asarray(curve, dtype=float)
    if curve.shape == (N_SAMPLES,):
        return curve
    return np.interp(np.linspace(0, 1, N_SAMPLES), np.linspace(0, 1, curve.size), curve)


def absent() -> np.ndarray:
    return np.full(N_SAMPLES, np.nan)


def formats() -> dict[str, Callable[..., Any]]:
    from shared.gaitdata.importers.c3d import import_c3d
    from shared.gaitdata.importers.embry import import_embry
    from shared.gaitdata.importers.fukuchi import import_fukuchi

    return {"fukuchi": import_fukuchi, "embry": import_embry, "c3d": import_c3d}
