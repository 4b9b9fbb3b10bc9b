"""JSON that every parser reads: no NaN or Infinity, which `json.dumps` writes by default but the JSON
standard (and jq, JavaScript, Go) does not have.

A non-finite number means "no value" here (an evaluation that did not run, a loss of a skipped
update), so it is written as null, deliberately; anything else that JSON cannot hold still raises.
"""

from __future__ import annotations

import json
import math
from typing import Any


def finite(value: Any) -> Any:
    """`value` with every non-finite float (nested in dicts, lists, tuples) replaced by None."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite(v) for v in value]
    if hasattr(value, "item") and hasattr(value, "dtype") and getattr(value, "ndim", None) == 0:
        return finite(value.item())  # a numpy or torch scalar
    return value


def dumps(value: Any, **kwargs: Any) -> str:
    """json.dumps of `finite(value)`, with allow_nan=False as the guard that nothing slipped through."""
    return json.dumps(finite(value), allow_nan=False, **kwargs)


def row_with_nan(row: dict[str, Any]) -> dict[str, Any]:
    """A flat metrics row as written by `dumps`, its nulls read back as nan, so that code computing
    on the row (float(row[k]), np.mean) sees the missing value it was before writing."""
    return {k: math.nan if v is None else v for k, v in row.items()}
