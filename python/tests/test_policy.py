"""The Policy base class on the protocol alone (no simulator): answers of each shape, and the
offline track's ranked positions and candidate gallery.

Run: python3 -m unittest discover python/tests
"""
import io
import json
import tempfile
import unittest
from pathlib import Path

import numpy as np
from PIL import Image

from uavnav import Policy
from uavnav.policy import _answer


class Nearest(Policy):
    """Ranks the candidates by distance to the dead-reckoned place, best first."""

    def act(self, observation):
        here = observation["positions_dr"][-1]
        positions = observation["candidate_positions"]
        order = np.argsort(np.hypot(*(positions - here).T), kind="stable")
        return positions[order[: observation.get("rank", 1)]]


class Answers(unittest.TestCase):
    def test_each_shape_of_action_is_its_answer(self):
        self.assertEqual(_answer(12.5), {"heading_deg": 12.5})
        self.assertEqual(_answer((1, 2)), {"position": [1.0, 2.0]})
        self.assertEqual(_answer(np.array([[1, 2]])), {"position": [1.0, 2.0]})
        self.assertEqual(_answer(np.array([[1, 2], [3, 4], [5, 6]])),
                         {"position": [1.0, 2.0], "alternatives": [[3.0, 4.0], [5.0, 6.0]]})
        with self.assertRaises(ValueError):
            _answer([1, 2, 3])

    def test_an_offline_step_is_answered_with_ranked_positions(self):
        with tempfile.TemporaryDirectory() as tmp:
            paths = []
            for i in range(4):
                path = Path(tmp) / f"c{i}.png"
                Image.new("RGB", (8, 4), (i, 0, 0)).save(path)
                paths.append(str(path))
            camera = {"hfov_deg": 79.9, "width_px": 8, "height_px": 4}
            reset = {"type": "reset", "flight_id": 0, "route_id": 0, "seed": 1, "track": "full",
                     "end_frame": paths[0], "step_m": 30.0, "history_frames": 2, "camera": camera}
            candidates = [{"path": p, "position": [30.0 * i, 0.0], "heading_deg": 0.0} for i, p in enumerate(paths)]
            step = {"type": "step", "step": 0, "rank": 3, "candidates": candidates,
                    "frames": [{"path": paths[1], "step": 0, "position_dr": [62.0, 0.0], "heading_deg": 0.0}]}
            lines = [json.dumps(m) for m in (reset, step, step, {"type": "shutdown"})]
            out = io.StringIO()
            Nearest().run(stdin=io.StringIO("\n".join(lines) + "\n"), stdout=out)
            replies = [json.loads(line) for line in out.getvalue().splitlines()]
        self.assertEqual(replies[0], {"type": "ready"})
        self.assertEqual(replies[1], {"position": [60.0, 0.0], "alternatives": [[90.0, 0.0], [30.0, 0.0]]})
        self.assertEqual(replies[2], replies[1])


if __name__ == "__main__":
    unittest.main()
