#!/usr/bin/env python3
"""The reference the dataset build is measured against: a Python/PIL pipeline that cuts the
same frames the old way (crop a square around the position, rotate it to the heading, crop
the footprint, resize to the frame size, PNG-encode with PIL's defaults), on one core.

  pil_reference.py DATASET MAP [FRAMES]

Poses come from DATASET's frames table, pixels from MAP (bands 1-3). Prints frames/s.
"""
import io, json, math, pathlib, sys, time

import pyarrow.parquet as pq
from PIL import Image

Image.MAX_IMAGE_PIXELS = None


def main(dataset, map_path, count):
    root = pathlib.Path(dataset)
    manifest = json.loads((root / "manifest.json").read_text())
    c0, c1, c2, c3, c4, c5 = manifest["source_map"]["map_from_pixel"]
    det = c1 * c5 - c2 * c4
    camera = manifest["preset"]["camera"]
    width, height = camera["width_px"], camera["height_px"]
    tan_half = math.tan(math.radians(camera["hfov_deg"]) / 2)
    # The first frames of the frames table (frames-train.parquet; frames.parquet before 1.1.0).
    first = next(root / n for n in ("frames.parquet", "frames-train.parquet", "frames-test.parquet") if n in manifest["files"])
    poses = pq.read_table(first, columns=["x_m", "y_m", "altitude_m", "heading_deg"]).slice(0, count).to_pylist()
    ortho = Image.open(map_path)
    ortho = Image.merge("RGB", ortho.split()[:3])
    metres_per_px = math.sqrt(abs(det))
    started = time.perf_counter()
    for p in poses:
        dx, dy = p["x_m"] - c0, p["y_m"] - c3
        col = (c5 * dx - c2 * dy) / det
        row = (-c4 * dx + c1 * dy) / det
        w = 2 * p["altitude_m"] * tan_half / metres_per_px
        h = w * height / width
        r = math.hypot(w, h) / 2 + 1
        square = ortho.crop((int(col - r), int(row - r), int(col + r), int(row + r)))
        turned = square.rotate(90 - p["heading_deg"], resample=Image.BILINEAR)
        cx, cy = turned.width / 2, turned.height / 2
        view = turned.crop((int(cx - w / 2), int(cy - h / 2), int(cx + w / 2), int(cy + h / 2)))
        view = view.resize((width, height), Image.BILINEAR)
        view.save(io.BytesIO(), "PNG")
    elapsed = time.perf_counter() - started
    print(f"pil_reference: {len(poses)} frames in {elapsed:.2f} s = {len(poses) / elapsed:.1f} frames/s on 1 core")


if __name__ == "__main__":
    if len(sys.argv) not in (3, 4):
        sys.exit(__doc__)
    main(sys.argv[1], sys.argv[2], int(sys.argv[3]) if len(sys.argv) == 4 else 500)
