#!/usr/bin/env python3
"""Environment speed: the `oracle` flown through the Python package against `uavnav bench`'s
own steps/s, on the same flights, in one run. The oracle in Python answers the true position
from `info["position"]` with `action="position"`, which is what the built-in oracle answers,
so both fly the same tracks (checked). Prints a Markdown table; benchmark/env_speed.sh
publishes it.

  python3 benchmark/env_speed.py DATASET [SCENARIO] [BINARY] [ROUNDS]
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
SHARDS = 6  # the one-env runs and bench on 1 thread take turns over this many parts of the flights
IDENTITY = ("flight_id", "termination", "steps", "track_true", "track_dr", "headings_deg", "altitudes_m")


def bench(binary, dataset, scenario, threads, out, shard=None):
    command = [binary, "bench", "--dataset", dataset, "--scenario", scenario, "--model", "oracle",
               "--threads", str(threads), "--out", str(out), "--overwrite"]
    if shard is not None:
        command += ["--shard", f"{shard[0]}/{shard[1]}"]
    subprocess.run(command, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    results = json.loads((out / "results.json").read_text())
    steps = sum(f["steps"] for f in results["flights"])
    return results["flights"], steps, results["timing"]["wall_s"]


def single(env, flight_ids):
    records, steps = [], 0
    started = time.perf_counter()
    for flight_id in flight_ids:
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


def single_round(binary, dataset, scenario, tmp, shards):
    """bench on 1 thread and the two single envs over the same flights, shard by shard, each
    shard's three runs back to back in a rotating order: a slow spell of the machine then
    falls on all three alike. Returns each run's (flights or records, steps, wall) summed."""
    envs = {"single": uavnav.make_env(dataset, scenario, action="position", copy=True),
            "views": uavnav.make_env(dataset, scenario, action="position", copy=False)}
    ids = envs["single"].flight_ids()
    totals = {name: ([], 0, 0.0) for name in ("bench1", *envs)}
    order = list(totals)
    for shard in range(shards):
        for name in order[shard % 3:] + order[:shard % 3]:
            if name == "bench1":
                got = bench(binary, dataset, scenario, 1, Path(tmp) / "t1", (shard, shards))
            else:
                got = single(envs[name], [i for i in ids if i % shards == shard])
            records, steps, wall = totals[name]
            totals[name] = (records + got[0], steps + got[1], wall + got[2])
    return totals


def same(records, flights):
    by_id = {f["flight_id"]: f for f in flights}
    return all(all(r.get(k) == by_id[r["flight_id"]].get(k) for k in IDENTITY) for r in records)


def main():
    dataset = sys.argv[1]
    scenario = sys.argv[2] if len(sys.argv) > 2 else "default"
    binary = sys.argv[3] if len(sys.argv) > 3 else "target/release/uavnav"
    rounds = int(sys.argv[4]) if len(sys.argv) > 4 else 3
    # Each round flies every run once. A row's ratio is taken within a round, against its
    # reference flown beside it (the single envs shard by shard with bench on 1 thread, each
    # vector right after bench on 2 threads), and the row shows the round of the median ratio:
    # the host's slow spells, which last minutes, then fall on both sides of a ratio.
    per_round = []
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(rounds):
            runs = single_round(binary, dataset, scenario, tmp, SHARDS)
            for n in VECTORS:
                runs[f"bench2-{n}"] = bench(binary, dataset, scenario, 2, Path(tmp) / "t2")
                runs[f"vec{n}"] = vector(dataset, scenario, n, 2)
            runs["bench2-copied"] = bench(binary, dataset, scenario, 2, Path(tmp) / "t2")
            runs["copied"] = vector(dataset, scenario, COPIED, 2, copy=True)
            per_round.append(runs)
    reference_flights = per_round[0]["bench1"][0]
    equal = {name: all(same(r[name][0], reference_flights) for r in per_round) for name in per_round[0]}
    rows = [
        ("`uavnav bench --model oracle`, 1 thread", "bench1", None),
        ("`make_env`, one env (Python oracle), arrays of its own at each step, as Gymnasium asks", "single", "bench1"),
        ("`make_env(copy=False)`, one env, views (no copy)", "views", "bench1"),
    ]
    for n in VECTORS:
        rows += [(f"`uavnav bench --model oracle`, 2 threads (beside {n} envs)", f"bench2-{n}", None),
                 (f"`make_vec_env`, {n} envs on 2 threads", f"vec{n}", f"bench2-{n}")]
    rows += [(f"`uavnav bench --model oracle`, 2 threads (beside `copy=True`)", "bench2-copied", None),
             (f"`make_vec_env`, {COPIED} envs on 2 threads, `copy=True` (fresh arrays each step)", "copied",
              "bench2-copied")]
    print(f"The `{scenario}` scenario over `{dataset}`, every flight once per round, flown by the oracle, "
          f"{rounds} rounds. The one-env runs go shard by shard ({SHARDS} shards of the flights, by id) "
          "beside bench on 1 thread; each vector runs right after bench on 2 threads. A ratio is taken "
          "within a round, and each row shows the round whose ratio is the median of its rounds "
          "(a reference row: the round of the row below it).\n")
    print("| run | steps | wall (s) | steps/s | against bench (same threads) | Python layer's cost | "
          "cost in each round | tracks as bench's |")
    print("|---|---|---|---|---|---|---|---|")
    for label, name, reference in rows:
        if reference is None:
            # Shown from the round its first dependent row shows.
            dependent = next(n for _, n, r in rows if r == name)
            ratios = [rate(r[dependent]) / rate(r[name]) for r in per_round]
            pick = median_round(ratios)
            steps, wall = per_round[pick][name][1:]
            print(f"| {label} | {steps} | {wall:.2f} | {steps / wall:.0f} | - | - | - | "
                  f"{'yes' if equal[name] else 'NO'} |")
            continue
        ratios = [rate(r[name]) / rate(r[reference]) for r in per_round]
        pick = median_round(ratios)
        steps, wall = per_round[pick][name][1:]
        each = ", ".join(f"{100 * (1 - q):.1f}" for q in ratios)
        print(f"| {label} | {steps} | {wall:.2f} | {steps / wall:.0f} | {ratios[pick]:.3f}x | "
              f"{100 * (1 - ratios[pick]):.1f} % | {each} | {'yes' if equal[name] else 'NO'} |")
    print("\nA vector counts a few more steps than `bench`: the flights are one queue, and while its last "
          "flights end, the environments that are free start the queue again. Those steps are the "
          "environment's work and count in its steps/s; the tracks compared are each flight id's first flight.")


def rate(run):
    return run[1] / run[2]


def median_round(ratios):
    """The index of the median ratio (the lower of the middle two for an even count)."""
    order = sorted(range(len(ratios)), key=lambda i: ratios[i])
    return order[(len(order) - 1) // 2]


if __name__ == "__main__":
    main()
