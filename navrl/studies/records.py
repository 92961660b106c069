"""How a study's records name a file: relative to the repository, never where one machine keeps its checkout, so
that a committed record reads the same on a fresh clone."""

from __future__ import annotations

from pathlib import Path

__all__ = ["record_path"]

#: the checkout this navrl runs from (where `results/` lives), when it runs from one
_CHECKOUT = Path(__file__).resolve().parents[2]


def record_path(path: str | Path) -> str:
    """`path` relative to the working folder when it lies inside it, else relative to this navrl's checkout when it
    lies inside that (``results/study_published/policies/x.pt``), else as given."""
    p = Path(path)
    if not p.is_absolute():
        return p.as_posix()
    for root in (Path.cwd(), _CHECKOUT):
        try:
            return p.resolve().relative_to(root.resolve()).as_posix()
        except ValueError:
            continue
    return str(path)
