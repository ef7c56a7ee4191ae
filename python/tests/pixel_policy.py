"""A test policy whose every answer depends on the pixels of every view it holds, on the end
frame and on the dead-reckoned positions: if the environment showed anything other than what
a process policy receives, its flights would differ."""
import math
import sys

import numpy as np

from uavnav import Policy


class Pixels(Policy):
    def act(self, observation):
        frames = observation["frames"].astype(np.int64)
        mask = observation["frame_mask"]
        here = observation["positions_dr"][-1]
        end = observation["end"]
        # Stirs the heading by up to +-40 degrees with a hash of the pixels.
        stir = int((frames.sum(axis=(1, 2, 3)) * (1 + np.arange(len(mask))) * mask).sum())
        stir += int(observation["end_frame"][::7, ::5].astype(np.int64).sum()) + int(observation["step"])
        heading = math.degrees(math.atan2(end[1] - here[1], end[0] - here[0]))
        return heading + (stir % 81) - 40


if __name__ == "__main__":
    Pixels().run()
