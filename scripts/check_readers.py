#!/usr/bin/env python3
"""Reads every table of a uavnav dataset with pyarrow (and polars / DuckDB / pandas when they
are installed) and decodes a few images, proving the files are readable outside uavnav; and
loads the frames with Hugging Face `datasets`, whose Image feature must decode the image column
to PIL images (it does only when the column's Arrow type is the feature's, field for field), both
from one file and from the folder through its dataset card.

  check_readers.py DATASET
"""
import io, json, pathlib, sys

import pyarrow.parquet as pq
from PIL import Image


def main(dataset):
    root = pathlib.Path(dataset)
    manifest = json.loads((root / "manifest.json").read_text())
    for name, entry in sorted(manifest["files"].items()):
        if not name.endswith(".parquet"):
            continue
        table = pq.read_table(root / name)
        if table.num_rows != entry["rows"]:
            sys.exit(f"{name}: pyarrow reads {table.num_rows} rows, manifest says {entry['rows']}")
        print(f"pyarrow: {name}: {table.num_rows} rows, {table.num_columns} columns")
    parts = [n for n in ("frames-train.parquet", "frames-test.parquet") if n in manifest["files"]]
    frames = pq.read_table(root / parts[0], columns=["frame_id", "image"])
    size = (manifest["image"]["width_px"], manifest["image"]["height_px"])
    for row in frames.slice(0, 3).to_pylist():
        image = Image.open(io.BytesIO(row["image"]["bytes"]))
        if image.size != size or image.mode != "RGB":
            sys.exit(f"frame {row['frame_id']}: {image.size} {image.mode}, expected {size} RGB")
    print(f"pillow: decoded 3 images of {size[0]}x{size[1]} RGB")
    import datasets
    datasets.disable_progress_bars()
    # One file, as a user who points the parquet builder at it sees it.
    ds = datasets.load_dataset("parquet", data_files=str(root / parts[0]), split="train")
    feature = ds.features["image"]
    if not isinstance(feature, datasets.Image):
        sys.exit(f"datasets {datasets.__version__}: {parts[0]}'s image column is {feature}, not Image")
    image = ds[0]["image"]
    if not isinstance(image, Image.Image) or image.size != size:
        sys.exit(f"datasets {datasets.__version__}: ds[0]['image'] is {type(image).__name__}, not a {size} PIL image")
    print(f"datasets {datasets.__version__}: {parts[0]}: {ds.num_rows} rows, image decodes to PIL {image.size}")
    # The folder, through its card: the card's splits, with the manifest's counts.
    folder = datasets.load_dataset(str(root))
    counts = {s: manifest["files"][f"frames-{s}.parquet"]["rows"] for s in ("train", "test") if f"frames-{s}.parquet" in manifest["files"]}
    got = {name: split.num_rows for name, split in folder.items()}
    if got != counts:
        sys.exit(f"datasets {datasets.__version__}: load_dataset({root}) gives splits {got}, the manifest {counts}")
    print(f"datasets {datasets.__version__}: load_dataset(folder): splits {got}, from README.md")
    for module, read in [("polars", lambda m, p: m.read_parquet(p).height),
                         ("duckdb", lambda m, p: m.sql(f"select count(*) from '{p}'").fetchone()[0]),
                         ("pandas", lambda m, p: len(m.read_parquet(p)))]:
        try:
            lib = __import__(module)
        except ImportError:
            continue
        for part in parts:
            print(f"{module}: {part}: {read(lib, str(root / part))} rows")

if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    main(sys.argv[1])
