"""Result files are never replaced silently: the command-line tools refuse an existing output
unless ``--overwrite`` is given."""

from __future__ import annotations

import argparse
from collections.abc import Iterable
from pathlib import Path

__all__ = ["OutputExistsError", "refuse_existing", "positive_int"]


class OutputExistsError(FileExistsError):
    """An output file or directory of earlier results exists and ``--overwrite`` was not given."""


def refuse_existing(paths: Iterable[str | Path], overwrite: bool, command: str) -> None:
    """Raise :class:`OutputExistsError` naming every existing path unless ``overwrite``.

    A directory counts as existing only when it is not empty.
    """
    if overwrite:
        return
    found = []
    for p in map(Path, paths):
        if p.is_dir():
            if any(p.iterdir()):
                found.append(str(p))
        elif p.exists():
            found.append(str(p))
    if found:
        raise OutputExistsError(
            f"{command}: would overwrite earlier results: {', '.join(found)}; "
            f"pass --overwrite to replace them, or choose another --out"
        )


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    try:
        value = int(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from exc
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return value
