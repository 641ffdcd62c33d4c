"""A page's downloads stamped with their scenario: the scenario's short hash (:func:`scenario_hash`) and a CSV
that starts with the scenario as comment lines (:func:`csv_with_scenario`).
"""

from __future__ import annotations

import hashlib
import json

__all__ = ["scenario_hash", "csv_with_scenario"]


def scenario_hash(scenario: dict) -> str:
    """8 hex digits of the SHA-256 of a scenario (JSON, sorted keys): equal scenarios, equal stamps."""
    text = json.dumps(scenario, sort_keys=True, default=str, ensure_ascii=False)
    return hashlib.sha256(text.encode()).hexdigest()[:8]


def csv_with_scenario(frame, scenario: dict) -> str:
    """CSV text that starts with its scenario as ``# key: value`` lines (``pandas.read_csv(comment="#")``
    reads the table back)."""
    head = "".join(_header_lines(k, v) for k, v in scenario.items())
    return head + f"# scenario hash: {scenario_hash(scenario)}\n" + frame.to_csv(index=False)


def _header_lines(key: str, value) -> str:
    """``# key: value``, or for a table (a list of rows: the reference's steps, the disturbances) ``# key:`` and
    one ``#   cell, cell, …`` line per row."""
    if isinstance(value, (list, tuple)) and value and all(isinstance(r, (list, tuple)) for r in value):
        return f"# {key}:\n" + "".join(f"#   {', '.join(_flat(c) for c in row)}\n" for row in value)
    return f"# {key}: {_flat(value)}\n"


def _flat(value) -> str:
    if isinstance(value, (list, tuple)):
        return "; ".join(_flat(v) for v in value) or "none"
    if isinstance(value, dict):
        return "; ".join(f"{k} {_flat(v)}" for k, v in value.items()) or "none"
    return "–" if value is None else str(value).replace("\n", " ")
