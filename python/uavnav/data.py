"""A uavnav dataset folder as Hugging Face ``datasets``."""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["load_dataset"]

_TABLES = ("frames", "routes", "classes")


def load_dataset(folder, table: str = "frames", split=None, **kwargs):
    """The table ``table`` (``frames``, ``routes`` or ``classes``) of a dataset built by
    ``uavnav build`` (or ``uavnav release``) with Hugging Face ``datasets``: for the frames
    and routes, a ``datasets.DatasetDict`` keyed by their ``split`` column (``train``,
    ``test``; a release has ``train`` only), or the one ``split`` asked for; the classes, one
    ``datasets.Dataset``. The frames' ``image`` column decodes to PIL images. Keywords go to
    ``datasets.load_dataset`` (which, as always, converts the table into its cache first)."""
    import datasets

    folder = Path(os.fspath(folder))
    if table not in _TABLES:
        raise ValueError(f"table {table!r}: expected one of {', '.join(_TABLES)}")
    if not (folder / "manifest.json").is_file():
        raise FileNotFoundError(f"{folder}: not a uavnav dataset (no manifest.json)")
    path = folder / f"{table}.parquet"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: missing")
    whole = datasets.load_dataset("parquet", data_files={"table": str(path)}, split="table", **kwargs)
    if "split" not in whole.column_names:
        if split is not None:
            raise ValueError(f"{path}: the {table} table has no splits")
        return whole
    names = sorted(set(whole.unique("split")))
    if split is not None and split not in names:
        raise ValueError(f"{path}: no {split!r} split; it has {', '.join(names)}")

    def part(name):
        return whole.filter(lambda s: s == name, input_columns=["split"])

    if split is not None:
        return part(split)
    return datasets.DatasetDict({name: part(name) for name in names})
