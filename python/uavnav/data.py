"""A uavnav dataset folder as Hugging Face ``datasets``."""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["load_dataset"]

_CONFIGS = ("frames", "routes", "classes")


def load_dataset(folder, table: str = "frames", split=None, **kwargs):
    """The table ``table`` (``frames``, ``routes`` or ``classes``) of a dataset folder written
    by ``uavnav build``, ``ingest``, ``split`` or ``release``, loaded through its dataset card
    (``README.md``) exactly as ``datasets.load_dataset(folder, table)`` loads it: the frames as
    a ``datasets.DatasetDict`` of the card's splits (``train`` and ``test``; a release has
    ``train`` only) whose ``image`` column decodes to PIL images; the routes and classes, which
    cover both splits, as one split named ``full``. ``split`` picks one split. Other keywords
    go to ``datasets.load_dataset``. What this adds is the check that the folder is a uavnav
    dataset with a card, and an error that says what to do when it is not."""
    import datasets

    folder = Path(os.fspath(folder))
    if table not in _CONFIGS:
        raise ValueError(f"table {table!r}: expected one of {', '.join(_CONFIGS)}")
    if not (folder / "manifest.json").is_file():
        raise FileNotFoundError(f"{folder}: not a uavnav dataset (no manifest.json)")
    if not (folder / "README.md").is_file():
        raise FileNotFoundError(
            f"{folder}: no dataset card (README.md); a dataset of schema 1.0.0 has none: "
            f"`uavnav split {folder} --rule <its rule>` rewrites it with one"
        )
    return datasets.load_dataset(str(folder), table, split=split, **kwargs)
