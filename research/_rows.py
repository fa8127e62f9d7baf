"""Table cells the research scripts share."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

REGIONS = ("entire", "non_reflective", "water")


def abs_rels(res: Mapping[str, Any]) -> str:
    """``evaluate``'s entire / non-reflective / water AbsRel as three Markdown table cells
    (``"0.1234 | 0.1456 | 0.0789"``, no outer bars)."""
    return " | ".join(f"{res[region]['abs_rel']:.4f}" for region in REGIONS)
