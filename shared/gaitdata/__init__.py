"""The gait data layer: the standard stride table (one row per gait cycle), its validation,
importers of public datasets, and a synthetic gait generator for tests and the simulator."""

from shared.gaitdata.table import (
    CURVE_COLUMNS,
    JOINT_COLUMN,
    N_SAMPLES,
    joint_curves,
    joint_present,
    labs,
    load_tables,
    person_groups,
    standard_table_paths,
    summarize_table,
    write_table,
)
from shared.gaitdata.validate import TableValidationError, ValidationReport, validate_table

__all__ = [
    "CURVE_COLUMNS",
    "JOINT_COLUMN",
    "N_SAMPLES",
    "TableValidationError",
    "ValidationReport",
    "joint_curves",
    "joint_present",
    "labs",
    "load_tables",
    "person_groups",
    "standard_table_paths",
    "summarize_table",
    "validate_table",
    "write_table",
]
