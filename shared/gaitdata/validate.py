"""Validation of the standard stride table: every problem names its row and column.

`validate_table(df)` returns a `ValidationReport` (ok / issues / bad rows); `strict=True` raises
`TableValidationError` carrying the report. Curves may be absent (None or all-NaN): a present curve
must have exactly 101 finite samples inside the joint's physiological range.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from shared.errors import ExoError
from shared.gaitdata.table import JOINT_COLUMN, N_SAMPLES, REQUIRED_COLUMNS

# degrees; wide enough for pathological but real walking (e.g. a -15 deg knee in schreiber2019), narrow
# enough to catch radians, swapped signs of 180 deg wraps and unit mix-ups
PHYSIOLOGICAL_RANGE_DEG: dict[str, tuple[float, float]] = {
    "hip_flexion_deg": (-45.0, 100.0),
    "hip_abduction_deg": (-35.0, 40.0),
    "knee_flexion_deg": (-20.0, 120.0),
}
# (low, high, may be NaN): plausible values of the scalar columns
PLAUSIBLE: dict[str, tuple[float, float, bool]] = {
    "age_years": (1.0, 110.0, True),
    "height_m": (0.8, 2.3, True),
    "mass_kg": (15.0, 250.0, True),
    "speed_m_s": (0.05, 4.0, False),
    "incline_deg": (-45.0, 45.0, False),
    "stride_time_s": (0.3, 8.0, True),
}
SEXES = {"F", "M"}
LEGS = {"L", "R"}
MAX_ISSUES_PER_KIND = 1000  # keep the report readable on a badly broken file


@dataclass(frozen=True)
class Issue:
    row: int | None  # position in the table (0-based); None for table-level problems
    column: str
    message: str

    def __str__(self) -> str:
        where = "table" if self.row is None else f"row {self.row}"
        return f"{where}, column {self.column}: {self.message}"


@dataclass
class ValidationReport:
    n_rows: int
    issues: list[Issue] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.issues

    @property
    def bad_rows(self) -> list[int]:
        return sorted({i.row for i in self.issues if i.row is not None})

    def by_column(self) -> dict[str, int]:
        counts: dict[str, int] = {}
        for issue in self.issues:
            counts[issue.column] = counts.get(issue.column, 0) + 1
        return counts

    def __str__(self) -> str:
        if self.ok:
            return f"{self.n_rows} rows, no problems"
        head = f"{self.n_rows} rows, {len(self.issues)} problems in {len(self.bad_rows)} rows"
        lines = [str(i) for i in self.issues[:20]]
        more = [f"... and {len(self.issues) - 20} more"] if len(self.issues) > 20 else []
        return "\n".join([head, *lines, *more])

    def raise_if_invalid(self) -> None:
        if not self.ok:
            raise TableValidationError(self)


class TableValidationError(ExoError, ValueError):
    def __init__(self, report: ValidationReport) -> None:
        super().__init__(str(report))
        self.report = report


def _is_missing(value: object) -> bool:
    if value is None or value is pd.NA:
        return True
    return isinstance(value, float) and math.isnan(value)


def _check_curve(row: int, column: str, value: object, issues: list[Issue]) -> None:
    if _is_missing(value):
        return  # joint absent in this source
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        issues.append(Issue(row, column, f"not a list of numbers ({type(value).__name__})"))
        return
    if arr.ndim != 1 or arr.shape[0] != N_SAMPLES:
        issues.append(Issue(row, column, f"{arr.size} samples, expected {N_SAMPLES}"))
        return
    finite = np.isfinite(arr)
    if not finite.any():
        return  # all-NaN = absent
    if not finite.all():
        bad = np.flatnonzero(~finite)
        issues.append(Issue(row, column, f"non-finite values inside a present curve at samples {bad[:10].tolist()}"
                                         + (" ..." if bad.size > 10 else "")))
        return
    lo, hi = PHYSIOLOGICAL_RANGE_DEG[column]
    outside = np.flatnonzero((arr < lo) | (arr > hi))
    if outside.size:
        k = outside[np.argmax(np.abs(arr[outside] - (lo + hi) / 2))]
        issues.append(Issue(row, column, f"{outside.size} samples outside the physiological range [{lo:g}, {hi:g}] "
                                         f"deg, e.g. {arr[k]:.1f} at {k} %"))


def _check_scalars(df: pd.DataFrame, issues: list[Issue]) -> None:
    for column, (lo, hi, nan_ok) in PLAUSIBLE.items():
        values = pd.to_numeric(df[column], errors="coerce").to_numpy(dtype=float)
        not_number = df[column].notna().to_numpy() & np.isnan(values)
        missing = np.isnan(values) & ~not_number
        out = (values < lo) | (values > hi) | np.isinf(values)
        for row in np.flatnonzero(not_number)[:MAX_ISSUES_PER_KIND]:
            issues.append(Issue(int(row), column, f"not a number: {df[column].iloc[row]!r}"))
        if not nan_ok:
            for row in np.flatnonzero(missing)[:MAX_ISSUES_PER_KIND]:
                issues.append(Issue(int(row), column, "missing (NaN)"))
        for row in np.flatnonzero(out)[:MAX_ISSUES_PER_KIND]:
            issues.append(Issue(int(row), column, f"implausible value {values[row]:g} (expected {lo:g}..{hi:g})"))


def _check_labels(df: pd.DataFrame, issues: list[Issue]) -> None:
    for column in ("dataset", "subject_id"):
        empty = df[column].isna().to_numpy() | (df[column].astype(str).str.strip() == "").to_numpy()
        for row in np.flatnonzero(empty)[:MAX_ISSUES_PER_KIND]:
            issues.append(Issue(int(row), column, "empty"))
    for column, allowed in (("sex", SEXES), ("leg", LEGS)):
        values = df[column]
        bad = values.notna().to_numpy() & ~values.isin(allowed).to_numpy()
        for row in np.flatnonzero(bad)[:MAX_ISSUES_PER_KIND]:
            issues.append(Issue(int(row), column, f"{values.iloc[row]!r} not one of {sorted(allowed)} or null"))


def validate_table(df: pd.DataFrame, strict: bool = False) -> ValidationReport:
    """Check a standard stride table; `strict` raises TableValidationError on any problem."""
    report = ValidationReport(n_rows=len(df))
    missing = [c for c in REQUIRED_COLUMNS if c not in df.columns]
    for column in missing:
        report.issues.append(Issue(None, column, "required column missing"))
    if not missing:
        _check_labels(df, report.issues)
        _check_scalars(df, report.issues)
        for column in JOINT_COLUMN.values():
            for row, value in enumerate(df[column].to_numpy()):
                _check_curve(row, column, value, report.issues)
    if strict:
        report.raise_if_invalid()
    return report
