#!/usr/bin/env python3
"""A complete uavnav policy: pure pursuit along the planned route from the dead-reckoned
position. Speaks the JSON-lines protocol of `uavnav bench --model process:...`."""
import json, math, struct, sys


def png_size(path):  # width and height from the PNG's IHDR chunk
    with open(path, "rb") as f:
        return struct.unpack(">II", f.read(24)[16:24])


route, end, step, size = [], None, 30.0, None
for line in sys.stdin:
    message = json.loads(line)
    if message["type"] == "reset":
        route, end, step = message["route"], message["end"], message["step_m"]
        size = (message["camera"]["width_px"], message["camera"]["height_px"])
        reply = {"type": "ready"}
    elif message["type"] == "step":
        current = message["frames"][-1]  # oldest first; the last one is now
        if png_size(current["path"]) != size:
            sys.exit(f"unexpected frame size in {current['path']}")
        here = current["position_dr"]
        nearest = min(range(len(route)), key=lambda i: math.dist(route[i], here))
        ahead = [p for p in route[nearest:] if math.dist(p, here) >= step]
        target = ahead[0] if ahead else end
        reply = {"heading_deg": math.degrees(math.atan2(target[1] - here[1], target[0] - here[0]))}
    else:  # shutdown
        break
    print(json.dumps(reply), flush=True)
