"""A built dataset folder loads with Hugging Face ``datasets`` through its card: the card's
splits, the manifest's counts, PIL images; uavnav.load_dataset gives the same; a release has
the train split only."""
import json
import os
import subprocess
import tempfile
import unittest
from pathlib import Path

import uavnav

ROOT = Path(__file__).resolve().parents[2]
DATASET = Path(os.environ.get("UAVNAV_TEST_DATASET", ROOT / "out" / "quick"))
UAVNAV_BIN = os.environ.get("UAVNAV_BIN", str(ROOT / "target" / "release" / "uavnav"))


def card_header(folder):
    """The YAML header of a folder's README.md, parsed."""
    import yaml

    text = (folder / "README.md").read_text()
    head, sep, _ = text[len("---\n"):].partition("\n---\n")
    assert text.startswith("---\n") and sep, "README.md has no YAML header"
    return yaml.safe_load(head)


class LoadDataset(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        if not (DATASET / "manifest.json").is_file():
            raise unittest.SkipTest(f"{DATASET}: no dataset; build one with uavnav build --preset quick")
        import datasets

        datasets.disable_progress_bars()  # the test log shows the results, not datasets' bars
        cls.manifest = json.loads((DATASET / "manifest.json").read_text())

    def check_folder(self, folder, manifest, splits):
        import datasets
        from PIL import Image

        header = card_header(folder)
        frames = next(c for c in header["configs"] if c["config_name"] == "frames")
        self.assertEqual([f["split"] for f in frames["data_files"]], splits)
        loaded = datasets.load_dataset(str(folder))
        self.assertEqual(list(loaded), splits)
        for name, rows in loaded.items():
            self.assertEqual(len(rows), manifest["counts"][f"{name}_frames"])
            self.assertEqual(set(rows.unique("split")), {name})
        image = loaded[splits[0]][0]["image"]
        self.assertIsInstance(image, Image.Image)
        self.assertEqual(image.size, (manifest["image"]["width_px"], manifest["image"]["height_px"]))
        return loaded

    def test_the_folder_loads_with_the_cards_splits_and_pil_images(self):
        loaded = self.check_folder(DATASET, self.manifest, ["train", "test"])
        ours = uavnav.load_dataset(DATASET)
        self.assertEqual(list(ours), list(loaded))
        self.assertEqual(ours["test"]["frame_id"], loaded["test"]["frame_id"])
        self.assertEqual(len(uavnav.load_dataset(DATASET, split="test")), self.manifest["counts"]["test_frames"])

    def test_a_release_has_the_train_split_only(self):
        with tempfile.TemporaryDirectory() as tmp:
            public = Path(tmp) / "public"
            subprocess.run([UAVNAV_BIN, "release", str(DATASET), "--out", str(public)], check=True,
                           capture_output=True)
            manifest = json.loads((public / "manifest.json").read_text())
            self.check_folder(public, manifest, ["train"])

    def test_the_other_tables_and_bad_input(self):
        routes = uavnav.load_dataset(DATASET, table="routes")
        self.assertEqual(list(routes), ["full"])
        self.assertEqual(len(routes["full"]), self.manifest["counts"]["routes"])
        self.assertEqual(sorted(set(routes["full"]["split"])), ["test", "train"])
        classes = uavnav.load_dataset(DATASET, table="classes", split="full")
        self.assertEqual(len(classes), self.manifest["counts"]["classes"])
        with self.assertRaisesRegex(ValueError, "table 'nope'"):
            uavnav.load_dataset(DATASET, table="nope")
        with self.assertRaisesRegex(FileNotFoundError, "not a uavnav dataset"):
            uavnav.load_dataset(DATASET / "missing")
        with tempfile.TemporaryDirectory() as tmp:
            (Path(tmp) / "manifest.json").write_text("{}")
            with self.assertRaisesRegex(FileNotFoundError, "no dataset card"):
                uavnav.load_dataset(tmp)


if __name__ == "__main__":
    unittest.main()
