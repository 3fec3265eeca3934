"""Benchmark output: a JSON file and a markdown table beside it, plus a printed table."""

from __future__ import annotations

import json
import platform
import time
from pathlib import Path
from typing import Any


def machine_info() -> dict[str, Any]:
    """What the figures were measured on."""
    import os

    return {
        "python": platform.python_version(),
        "machine": platform.machine(),
        "cpus": os.cpu_count(),
        "time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def markdown_table(rows: list[dict[str, Any]]) -> str:
    """Rows of dicts as a markdown table (columns in first-seen order)."""
    cols: list[str] = []
    for r in rows:
        cols += [k for k in r if k not in cols and not isinstance(r[k], dict | list)]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(_fmt(r.get(c, "")) for c in cols) + " |" for r in rows]
    return "\n".join(lines)


def write_results(
    json_path: Path | str, name: str, results: dict[str, Any], rows: list[dict[str, Any]]
) -> None:
    """Write ``results`` as JSON at ``json_path``, the table as .md beside it, and print the table."""
    path = Path(json_path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {"benchmark": name, "machine": machine_info(), **results}
    path.write_text(json.dumps(payload, indent=2, default=float), encoding="utf-8")
    table = markdown_table(rows)
    path.with_suffix(".md").write_text(f"# {name}\n\n{table}\n", encoding="utf-8")
    print(table)
    print(f"\nwrote {path} and {path.with_suffix('.md')}")
