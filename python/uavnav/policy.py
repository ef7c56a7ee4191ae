"""A base class for ``process:`` submissions to ``uavnav bench``.

Subclass :class:`Policy`, implement :meth:`Policy.act` (and :meth:`Policy.reset` if the policy
keeps state per flight), and end the script with ``MyPolicy().run()``. The class speaks the
JSON-lines protocol on stdin/stdout (docs/submissions.md), decodes the PNG frames the runner
writes, and hands ``act`` the same observation dictionary a :class:`uavnav.FlightEnv` returns,
so one policy runs unchanged in the environment (training, rollouts) and as a submission::

    from uavnav import Policy

    class Straight(Policy):
        def act(self, observation):
            return 0.0          # a heading, degrees counter-clockwise from east

    if __name__ == "__main__":
        Straight().run()

This module needs only numpy and Pillow: it does not load the simulator, so it starts fast
inside the benchmark's sandbox. Each sandboxed flight starts a fresh process; what the script
does before its first answer (imports, loading weights) counts against ``bench
--start-timeout`` (60 s by default), each later answer against ``--step-timeout`` (10 s).
"""

from __future__ import annotations

import json
import math
import sys
from typing import Any, Optional

import numpy as np

__all__ = ["Policy"]


def _read_png(path: str) -> np.ndarray:
    from PIL import Image

    with Image.open(path) as image:
        return np.asarray(image.convert("RGB"), dtype=np.uint8)


def _answer(action: Any) -> dict:
    """A heading (a number or a one-element array), a position (two numbers), or ranked
    positions (an ``(n, 2)`` array, best first: the offline track's Recall@5 and SDM@5)."""
    if isinstance(action, dict):
        return action
    array = np.asarray(action, dtype=np.float64)
    if array.ndim == 2 and array.shape[1] == 2 and array.shape[0] >= 1:
        reply = {"position": [float(v) for v in array[0]]}
        if array.shape[0] > 1:
            reply["alternatives"] = [[float(x), float(y)] for x, y in array[1:]]
        return reply
    values = array.reshape(-1)
    if values.size == 1:
        return {"heading_deg": float(values[0])}
    if values.size == 2:
        return {"position": [float(values[0]), float(values[1])]}
    raise ValueError(f"an action is a heading (one number) or a position (two), got {values.size} numbers")


class Policy:
    """Override :meth:`act`; optionally :meth:`reset`. ``self.briefing`` holds the flight's
    reset message (as ``info["briefing"]`` of the environment's reset)."""

    briefing: Optional[dict] = None

    def reset(self, briefing: dict) -> None:
        """A flight starts; ``briefing`` has ``flight_id``, ``seed``, ``track``, ``step_m``,
        ``history_frames``, ``camera`` and, on the full track, ``start``, ``end``, ``route``
        and ``crs``."""

    def act(self, observation: dict):
        """Returns a heading in degrees (a number) or a position estimate ``(x, y)``. On the
        offline track (``bench --offline``) ``observation["rank"]`` says how many positions
        count: an ``(n, 2)`` array of them, best first, is then scored for Recall@n and SDM@n."""
        raise NotImplementedError

    # -- the protocol ---------------------------------------------------------------------

    def _observation(self, message: dict) -> dict:
        brief = self.briefing or {}
        k = int(brief.get("history_frames", len(message["frames"])))
        frames = message["frames"][-k:]
        images = [_read_png(f["path"]) for f in frames]
        h, w = (images[0].shape[:2] if images else
                (brief["camera"]["height_px"], brief["camera"]["width_px"]))
        pad = k - len(frames)
        stack = np.zeros((k, h, w, 3), np.uint8)
        for slot, image in zip(range(pad, k), images):
            stack[slot] = image
        mask = np.zeros(k, np.int8)
        mask[pad:] = 1
        observation = {
            "frames": stack,
            "frame_mask": mask,
            "frame_steps": np.array([-1] * pad + [f["step"] for f in frames], np.int64),
            "positions_dr": np.array([[0.0, 0.0]] * pad + [f["position_dr"] for f in frames],
                                     np.float64).reshape(k, 2),
            "headings_deg": np.array([0.0] * pad + [f["heading_deg"] for f in frames], np.float64),
            "step": np.asarray(message["step"], np.int64),
            "end_frame": self._end_frame,
        }
        if "start" in brief:
            observation["start"] = np.asarray(brief["start"], np.float64)
            observation["end"] = np.asarray(brief["end"], np.float64)
        if "rank" in message:
            observation["rank"] = int(message["rank"])
        if "candidates" in message:
            cands = message["candidates"]
            # A candidate file is one view for the run (a route step's, or the route's gallery on
            # the offline track), so each is decoded once per flight.
            cache = self.__dict__.setdefault("_candidate_images", {})
            for c in cands:
                if c["path"] not in cache:
                    cache[c["path"]] = _read_png(c["path"])
            observation["candidates"] = np.stack([cache[c["path"]] for c in cands])
            observation["candidate_positions"] = np.array([c["position"] for c in cands], np.float64)
            observation["candidate_headings_deg"] = np.array([c["heading_deg"] for c in cands], np.float64)
        return observation

    def run(self, stdin=None, stdout=None) -> None:
        """Serves flights until the runner says shutdown or closes stdin."""
        stdin = sys.stdin if stdin is None else stdin
        stdout = sys.stdout if stdout is None else stdout
        for line in stdin:
            message = json.loads(line)
            kind = message.get("type")
            if kind == "reset":
                briefing = {key: value for key, value in message.items() if key not in ("type", "end_frame")}
                self.briefing = briefing
                self._end_frame = _read_png(message["end_frame"])
                self._end_frame.flags.writeable = False
                self.__dict__["_candidate_images"] = {}
                self.reset(briefing)
                reply = {"type": "ready"}
            elif kind == "step":
                reply = _answer(self.act(self._observation(message)))
                for value in reply.values():
                    if not all(math.isfinite(v) for v in np.asarray(value, np.float64).reshape(-1)):
                        raise ValueError(f"non-finite action {reply}")
            else:
                break
            stdout.write(json.dumps(reply) + "\n")
            stdout.flush()
