"""A uavnav dataset folder as Hugging Face ``datasets``."""

from __future__ import annotations

import json
import os
from pathlib import Path

__all__ = ["load_dataset"]

_TABLES = ("frames", "routes", "classes")


def _split_files(folder: Path, table: str) -> dict:
    """The table's per-split files, as the dataset card lists them, or None without a card."""
    manifest = json.loads((folder / "manifest.json").read_text())
    files = manifest.get("files", {})
    splits = {}
    for name in sorted(files):
        stem = name[: -len(".parquet")] if name.endswith(".parquet") else None
        if stem and stem.startswith(f"{table}-"):
            splits[stem[len(table) + 1:]] = str(folder / name)
    return splits


def load_dataset(folder, table: str = "frames", split=None, **kwargs):
    """The table ``table`` (``frames``, ``routes`` or ``classes``) of a dataset built by
    ``uavnav build`` (or ``uavnav release``) as a ``datasets.DatasetDict`` keyed by split
    (``train``, ``test``; a release has ``train`` only), or the one ``split`` asked for. The
    frames' ``image`` column decodes to PIL images. Keywords go to
    ``datasets.load_dataset``."""
    import datasets

    folder = Path(os.fspath(folder))
    if table not in _TABLES:
        raise ValueError(f"table {table!r}: expected one of {', '.join(_TABLES)}")
    if not (folder / "manifest.json").is_file():
        raise FileNotFoundError(f"{folder}: not a uavnav dataset (no manifest.json)")
    files = _split_files(folder, table)
    if not files:
        path = folder / f"{table}.parquet"
        if not path.is_file():
            raise FileNotFoundError(f"{path}: missing")
        whole = datasets.load_dataset("parquet", data_files={"all": str(path)}, split="all", **kwargs)
        if "split" not in whole.column_names:
            return whole if split is None else whole
        names = sorted(set(whole.unique("split")))
        result = datasets.DatasetDict(
            {name: whole.filter(lambda s, name=name: s == name, input_columns=["split"]) for name in names})
        return result if split is None else result[split]
    if split is not None:
        if split not in files:
            raise ValueError(f"{folder}: no {split!r} split of {table}; it has {', '.join(files)}")
        return datasets.load_dataset("parquet", data_files={split: files[split]}, split=split, **kwargs)
    return datasets.load_dataset("parquet", data_files=files, **kwargs)
