#!/usr/bin/env python3
"""Reads every table of a uavnav dataset with pyarrow (and polars / DuckDB / pandas when they
are installed) and decodes a few images, proving the files are readable outside uavnav; and
loads the frames with Hugging Face `datasets`, whose Image feature must decode the image column
to PIL images (it does only when the column's Arrow type is the feature's, field for field).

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
    frames = pq.read_table(root / "frames.parquet", columns=["frame_id", "image"])
    size = (manifest["image"]["width_px"], manifest["image"]["height_px"])
    for row in frames.slice(0, 3).to_pylist():
        image = Image.open(io.BytesIO(row["image"]["bytes"]))
        if image.size != size or image.mode != "RGB":
            sys.exit(f"frame {row['frame_id']}: {image.size} {image.mode}, expected {size} RGB")
    print(f"pillow: decoded 3 images of {size[0]}x{size[1]} RGB")
    import datasets
    datasets.disable_progress_bars()
    ds = datasets.load_dataset("parquet", data_files=str(root / "frames.parquet"), split="train")
    feature = ds.features["image"]
    if not isinstance(feature, datasets.Image):
        sys.exit(f"datasets {datasets.__version__}: frames.parquet's image column is {feature}, not Image")
    image = ds[0]["image"]
    if not isinstance(image, Image.Image) or image.size != size:
        sys.exit(f"datasets {datasets.__version__}: ds[0]['image'] is {type(image).__name__}, not a {size} PIL image")
    print(f"datasets {datasets.__version__}: frames.parquet: {ds.num_rows} rows, image decodes to PIL {image.size}")
    for module, read in [("polars", lambda m, p: m.read_parquet(p).height),
                         ("duckdb", lambda m, p: m.sql(f"select count(*) from '{p}'").fetchone()[0]),
                         ("pandas", lambda m, p: len(m.read_parquet(p)))]:
        try:
            lib = __import__(module)
        except ImportError:
            continue
        print(f"{module}: frames.parquet: {read(lib, str(root / 'frames.parquet'))} rows")


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    main(sys.argv[1])
