"""uavnav.load_dataset on a built dataset: the splits, decoded images, the other tables."""
import os
import unittest
from pathlib import Path

import uavnav

ROOT = Path(__file__).resolve().parents[2]
DATASET = Path(os.environ.get("UAVNAV_TEST_DATASET", ROOT / "out" / "quick"))


class LoadDataset(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        if not (DATASET / "manifest.json").is_file():
            raise unittest.SkipTest(f"{DATASET}: no dataset; build one with uavnav build --preset quick")
        import datasets

        datasets.disable_progress_bars()  # the test log shows the results, not datasets' bars

    def test_frames_come_as_splits_of_pil_images(self):
        import pyarrow.parquet as pq
        from PIL import Image

        splits = uavnav.load_dataset(DATASET)
        self.assertEqual(sorted(splits), ["test", "train"])
        table = pq.read_table(DATASET / "frames.parquet", columns=["split"]).column("split").to_pylist()
        for name, rows in splits.items():
            self.assertEqual(len(rows), table.count(name))
            self.assertEqual(set(rows.unique("split")), {name})
        image = splits["train"][0]["image"]
        self.assertIsInstance(image, Image.Image)
        self.assertEqual(image.size, (320, 180))
        self.assertEqual(len(uavnav.load_dataset(DATASET, split="test")), table.count("test"))

    def test_the_other_tables_and_bad_input(self):
        routes = uavnav.load_dataset(DATASET, table="routes")
        self.assertEqual(sorted(routes), ["test", "train"])
        with self.assertRaisesRegex(ValueError, "table 'nope'"):
            uavnav.load_dataset(DATASET, table="nope")
        with self.assertRaisesRegex(FileNotFoundError, "not a uavnav dataset"):
            uavnav.load_dataset(DATASET / "missing")


if __name__ == "__main__":
    unittest.main()
