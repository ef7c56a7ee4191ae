"""The example policy in a few lines, on the uavnav package's Policy base class: pure pursuit
along the planned route from the dead-reckoned position. The same class flies in
uavnav.make_env(...) and as `uavnav bench --model 'process:python3 pursuit_policy.py'`."""
import math

from uavnav import Policy


class Pursuit(Policy):
    def act(self, observation):
        here = observation["positions_dr"][-1]  # oldest first; the last one is now
        route, step = self.briefing["route"], self.briefing["step_m"]
        nearest = min(range(len(route)), key=lambda i: math.dist(route[i], here))
        ahead = [p for p in route[nearest:] if math.dist(p, here) >= step]
        target = ahead[0] if ahead else self.briefing["end"]
        return math.degrees(math.atan2(target[1] - here[1], target[0] - here[0]))


if __name__ == "__main__":
    Pursuit().run()
