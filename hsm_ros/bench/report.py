"""How a benchmark hands its table over: printed, and written where the results live."""

from __future__ import annotations

import sys
from pathlib import Path


def write_table(text: str, out: Path) -> None:
    """Print ``text`` (a Markdown table and its caption) and write it to ``out``, making its folder."""
    print(text, end="" if text.endswith("\n") else "\n")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)
    print(f"wrote {out}", file=sys.stderr)
