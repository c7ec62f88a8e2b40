"""The scenarios and campaigns that ship with fastrot, found by name.

In a source checkout they are `scenarios/` and `campaigns/` beside the package; an installed wheel
carries them as `fastrot/data/scenarios` and `fastrot/data/campaigns` (pyproject.toml), so
`fastrot run rolling_dive` and `fastrot suite` work from any folder.
"""

from __future__ import annotations

import tomllib
from pathlib import Path

from fastrot.scenario import ScenarioError

KINDS = ("scenarios", "campaigns")


def shipped_folder(kind: str) -> Path | None:
    """The folder of shipped scenarios or campaigns: the wheel's data, else the checkout's."""
    package = Path(__file__).resolve().parent
    for folder in (package / "data" / kind, package.parent / kind):
        if folder.is_dir() and any(folder.glob("*.toml")):
            return folder
    return None


def shipped(kind: str) -> list[Path]:
    folder = shipped_folder(kind)
    return sorted(folder.glob("*.toml")) if folder else []


def resolve(name: str, kind: str = "scenarios") -> Path:
    """`name` as a file if there is one, else the shipped scenario (or campaign) of that name."""
    path = Path(name)
    if path.exists() or path.suffix == ".toml" or "/" in name:
        return path
    for candidate in shipped(kind):
        if candidate.stem == name:
            return candidate
    names = ", ".join(candidate.stem for candidate in shipped(kind)) or "none"
    raise ScenarioError(f"{name}: no such file, and no shipped {kind[:-1]} of that name (shipped: {names})")


def describe(path: Path) -> str:
    """A shipped file's one-line description (its name when it has none)."""
    try:
        raw = tomllib.loads(path.read_text())
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        return "(unreadable)"
    table = raw.get("scenario") if "scenario" in raw and isinstance(raw.get("scenario"), dict) else raw.get("campaign")
    return (table or {}).get("description", "") if isinstance(table, dict) else ""
