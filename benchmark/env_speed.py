#!/usr/bin/env python3
"""Environment speed: the `oracle` flown through the Python package against `uavnav bench`'s
own steps/s, on the same flights, in one run. The oracle in Python answers the true position
from `info["position"]` with `action="position"`, which is what the built-in oracle answers,
so both fly the same tracks (checked). Prints a Markdown table; benchmark/env_speed.sh
publishes it.

  python3 benchmark/env_speed.py DATASET [SCENARIO] [BINARY]
"""
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import uavnav

VECTORS = (2, 8, 32)
COPIED = 8  # the vector size also measured with copy=True
IDENTITY = ("flight_id", "termination", "steps", "track_true", "track_dr", "headings_deg", "altitudes_m")


def bench(binary, dataset, scenario, threads, out):
    subprocess.run([binary, "bench", "--dataset", dataset, "--scenario", scenario, "--model", "oracle",
                    "--threads", str(threads), "--out", str(out), "--overwrite"], check=True,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    results = json.loads((out / "results.json").read_text())
    steps = sum(f["steps"] for f in results["flights"])
    return results, steps, results["timing"]["wall_s"]


def single(dataset, scenario, copy=True):
    env = uavnav.make_env(dataset, scenario, action="position", copy=copy)
    records, steps = [], 0
    started = time.perf_counter()
    for flight_id in env.flight_ids():
        obs, info = env.reset(options={"flight": flight_id})
        while True:
            obs, reward, terminated, truncated, info = env.step(np.asarray(info["position"]))
            steps += 1
            if terminated or truncated:
                records.append(info["record"])
                break
    return records, steps, time.perf_counter() - started


def vector(dataset, scenario, num_envs, threads, copy=False):
    env = uavnav.make_vec_env(dataset, scenario, num_envs=num_envs, action="position", threads=threads, copy=copy)
    total = len(env.flight_ids())
    records, steps, restarting = {}, 0, 0
    started = time.perf_counter()
    obs, infos = env.reset()
    while len(records) < total:
        # The oracle answers each environment's true position. A row whose flight ended or is
        # restarting is not read, so the info array itself is the next action.
        obs, rewards, terminated, truncated, infos = env.step(infos["position"])
        steps += num_envs - restarting  # an autoreset step moves nobody
        restarting = 0
        if "record" in infos:
            for i in np.flatnonzero(infos["_record"]):
                record = infos["record"][i]
                records.setdefault(record["flight_id"], record)
                restarting += 1
    return [records[k] for k in sorted(records)], steps, time.perf_counter() - started


def same(records, results):
    by_id = {f["flight_id"]: f for f in results["flights"]}
    return all(all(r.get(k) == by_id[r["flight_id"]].get(k) for k in IDENTITY) for r in records)


def main():
    dataset = sys.argv[1]
    scenario = sys.argv[2] if len(sys.argv) > 2 else "default"
    binary = sys.argv[3] if len(sys.argv) > 3 else "target/release/uavnav"
    rounds = int(sys.argv[4]) if len(sys.argv) > 4 else 3
    # The runs alternate, round after round, and each keeps its fastest round: a shared
    # machine's slow spells then hit every run alike instead of whichever ran during one.
    runs = {}
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(rounds):
            ref1, steps, wall = bench(binary, dataset, scenario, 1, Path(tmp) / "t1")
            runs.setdefault("bench1", []).append((steps, wall, True))
            ref2, steps, wall = bench(binary, dataset, scenario, 2, Path(tmp) / "t2")
            runs.setdefault("bench2", []).append((steps, wall, True))
            records, steps, wall = single(dataset, scenario)
            runs.setdefault("single", []).append((steps, wall, same(records, ref1)))
            records, steps, wall = single(dataset, scenario, copy=False)
            runs.setdefault("views", []).append((steps, wall, same(records, ref1)))
            for n in VECTORS:
                records, steps, wall = vector(dataset, scenario, n, 2)
                runs.setdefault(f"vec{n}", []).append((steps, wall, same(records, ref1)))
            records, steps, wall = vector(dataset, scenario, COPIED, 2, copy=True)
            runs.setdefault("copied", []).append((steps, wall, same(records, ref1)))
    best = {name: max(rs, key=lambda r: r[0] / r[1]) for name, rs in runs.items()}
    equal = {name: all(r[2] for r in rs) for name, rs in runs.items()}
    rate = {name: steps / wall for name, (steps, wall, _) in best.items()}
    rows = [
        ("`uavnav bench --model oracle`, 1 thread", "bench1", None),
        ("`uavnav bench --model oracle`, 2 threads", "bench2", None),
        ("`make_env`, one env (Python oracle), arrays of its own at each step, as Gymnasium asks", "single", "bench1"),
        ("`make_env(copy=False)`, one env, views (no copy)", "views", "bench1"),
        ("`make_vec_env`, 2 envs on 2 threads", "vec2", "bench2"),
    ] + [(f"`make_vec_env`, {n} envs on 2 threads", f"vec{n}", "bench2") for n in VECTORS[1:]] + [
        (f"`make_vec_env`, {COPIED} envs on 2 threads, `copy=True` (fresh arrays each step)", "copied", "bench2")]
    print(f"The `{scenario}` scenario over `{dataset}`, every flight once, flown by the oracle; "
          f"the fastest of {rounds} alternating rounds of each run.\n")
    print("| run | steps | wall (s) | steps/s | against bench (same threads) | Python layer's cost | tracks as bench's |")
    print("|---|---|---|---|---|---|---|")
    for label, name, reference in rows:
        steps, wall, _ = best[name]
        if reference is None:
            against, cost = "-", "-"
        else:
            ratio = rate[name] / rate[reference]
            against, cost = f"{ratio:.3f}x", f"{100 * (1 - ratio):.1f} %"
        print(f"| {label} | {steps} | {wall:.2f} | {rate[name]:.0f} | {against} | {cost} | "
              f"{'yes' if equal[name] else 'NO'} |")
    print("\nA vector counts a few more steps than `bench`: the flights are one queue, and while its last "
          "flights end, the environments that are free start the queue again. Those steps are the "
          "environment's work and count in its steps/s; the tracks compared are each flight id's first flight.")


if __name__ == "__main__":
    main()
