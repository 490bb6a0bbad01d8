"""Dataset roots and split folders on disk, shared by the file readers (``av1``, ``av2``).

Paths the user gives (a root, a split name) that do not exist become one-line ``UserError``s
that say where to get the data and how to point at it.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Callable, Optional

from lengthbench.core.errors import UserError

__all__ = ["resolve_root", "split_folder", "first_line"]


def resolve_root(root: Optional[os.PathLike | str], env: str, url: str, dataset: str) -> Path:
    """``root`` or ``$env``; UserError when neither names an existing folder."""
    if root is None or str(root) == "":
        root = os.environ.get(env, "")
        if not root:
            raise UserError(
                f"no {dataset} data root given: download {dataset} motion forecasting from {url} "
                f"and pass --data-root or set {env}"
            )
    path = Path(root).expanduser()
    if not path.is_dir():
        raise UserError(
            f"{dataset} data root {path} does not exist: download {dataset} motion forecasting "
            f"from {url} and pass --data-root or set {env}"
        )
    return path


def split_folder(root: Path, split: str, is_split: Callable[[Path], bool]) -> Path:
    """``root/split``; UserError naming the split and the splits that exist when it is not one."""
    path = root / split
    if not split or not path.is_dir() or not is_split(path):
        existing = sorted(p.name for p in root.iterdir() if p.is_dir() and not p.name.startswith(".") and is_split(p))
        raise UserError(f"split {split!r} not found under {root} (splits there: {', '.join(existing) or 'none'})")
    return path



def first_line(error: BaseException) -> str:
    """The first line of an error's message (its type name when the message is empty)."""
    text = str(error).strip().splitlines()
    return text[0] if text else type(error).__name__
