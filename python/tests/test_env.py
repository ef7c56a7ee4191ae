"""The Python package against the simulator: Gymnasium's checker passes, a flight replayed
through the environment is bench's flight, and the vector environment flies the same flights.

Needs a built dataset (UAVNAV_TEST_DATASET, default out/quick) and the uavnav binary
(UAVNAV_BIN, default target/release/uavnav). Run: python3 -m unittest discover python/tests
"""
import json
import os
import subprocess
import sys
import tempfile
import unittest
import warnings
from pathlib import Path

import numpy as np

import uavnav

ROOT = Path(__file__).resolve().parents[2]
DATASET = Path(os.environ.get("UAVNAV_TEST_DATASET", ROOT / "out" / "quick"))
BINARY = Path(os.environ.get("UAVNAV_BIN", ROOT / "target" / "release" / "uavnav"))
sys.path.insert(0, str(Path(__file__).parent))
from pixel_policy import Pixels  # noqa: E402

IDENTITY = ("flight_id", "set", "trial", "route_id", "termination", "steps", "effect", "end", "track_true",
            "track_dr", "headings_deg", "altitudes_m")


def fly(env, policy, flight_id, seed):
    obs, info = env.reset(seed=seed, options={"flight": flight_id})
    policy.briefing = info["briefing"]
    policy.reset(info["briefing"])
    while True:
        obs, reward, terminated, truncated, info = env.step(np.array([policy.act(obs)]))
        if terminated or truncated:
            return info["record"]


class Env(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        if not (DATASET / "manifest.json").is_file():
            raise unittest.SkipTest(f"{DATASET}: no dataset; build one with uavnav build --preset quick")

    def test_gymnasium_checker_passes(self):
        from gymnasium.utils.env_checker import check_env

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the unbounded position boxes
            check_env(uavnav.make_env(DATASET, "quick"), skip_render_check=True)
            check_env(uavnav.make_env(DATASET, "quick", action="position", track="paper"), skip_render_check=True)
            check_env(uavnav.make_env(DATASET, "quick", candidates=5), skip_render_check=True)

    def test_a_replayed_flight_is_benchs_flight(self):
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "bench"
            policy = Path(__file__).with_name("pixel_policy.py")
            subprocess.run([str(BINARY), "bench", "--dataset", str(DATASET), "--scenario", "quick", "--seed", "5",
                            "--model", f"process:{sys.executable} {policy}", "--out", str(out), "--threads", "2"],
                           check=True, stdout=subprocess.DEVNULL)
            results = json.loads((out / "results.json").read_text())
        env = uavnav.make_env(DATASET, "quick")
        flown = results["flights"]
        self.assertGreater(len(flown), 10)
        for bench in flown:
            self.assertNotIn("policy_failed", json.dumps(bench["termination"]))
            ours = fly(env, Pixels(), bench["flight_id"], 5)
            for key in IDENTITY:
                self.assertEqual(ours.get(key), bench.get(key), f"flight {bench['flight_id']}: {key}")

    def test_the_vector_env_flies_the_single_envs_flights(self):
        vec = uavnav.make_vec_env(DATASET, "quick", num_envs=2, set="ideal")
        single = uavnav.make_env(DATASET, "quick", set="ideal")
        obs, infos = vec.reset(seed=3)
        ids = list(infos["flight_id"])
        self.assertEqual(ids, single.flight_ids()[:2])
        headings = np.full((2, 1), 30.0)
        records = {}
        for _ in range(400):
            obs, rewards, terminated, truncated, infos = vec.step(headings)
            for i in np.flatnonzero(terminated | truncated):
                record = infos["record"][i]
                records.setdefault(int(record["flight_id"]), record)
            if len(records) >= 2:
                break
        self.assertEqual(sorted(records), sorted(ids))
        for flight_id, record in records.items():
            obs, info = single.reset(seed=3, options={"flight": flight_id})
            while True:
                obs, reward, terminated, truncated, info = single.step(np.array([30.0]))
                if terminated or truncated:
                    break
            for key in IDENTITY:
                self.assertEqual(info["record"].get(key), record.get(key), f"flight {flight_id}: {key}")

    def test_every_vector_observation_is_the_single_envs(self):
        # Flights long enough for the frame window to wrap several times (its strip is 4 K
        # slots), through an end (the row repeats its last view) and the next flight's start.
        vec = uavnav.make_vec_env(DATASET, "quick", num_envs=2, threads=2)
        single = uavnav.make_env(DATASET, "quick")
        obs, infos = vec.reset(seed=4)
        mine = []  # environment 0's observations, copied, until its second flight starts
        flights = [int(infos["flight_id"][0])]
        started = [int(i) for i in infos["flight_id"]]  # every flight started, in order
        headings = np.array([[20.0], [200.0]])
        ending = np.zeros(2, bool)
        for _ in range(400):
            mine.append({key: np.array(value[0]) for key, value in obs.items()})
            obs, rewards, terminated, truncated, infos = vec.step(headings)
            started += [int(infos["flight_id"][i]) for i in np.flatnonzero(ending)]
            ending = terminated | truncated
            if ending[0]:
                ended = {key: np.array(value[0]) for key, value in obs.items()}
                obs, _, _, _, infos = vec.step(headings)
                started += [int(infos["flight_id"][i]) for i in np.flatnonzero(ending)]
                flights.append(int(infos["flight_id"][0]))
                break
        self.assertGreater(len(mine), 3 * 4 * 5, "the flight is long enough to wrap the window")
        self.assertEqual(started, vec.flight_ids()[:len(started)], "the flights are taken in the queue's order")
        first, _ = single.reset(seed=4, options={"flight": flights[0]})
        seen = [first]
        while True:
            step, reward, terminated, truncated, info = single.step(np.array([20.0]))
            if terminated or truncated:
                last = step
                break
            seen.append(step)
        self.assertEqual(len(seen), len(mine))
        for t, (a, b) in enumerate(zip(mine, seen)):
            for key in b:
                np.testing.assert_array_equal(a[key], b[key], err_msg=f"step {t}: {key}")
        for key in last:
            np.testing.assert_array_equal(ended[key], last[key], err_msg=f"the ending step: {key}")
        start, _ = single.reset(seed=4, options={"flight": flights[1]})
        for key in start:
            np.testing.assert_array_equal(obs[key][0], start[key], err_msg=f"the next flight's start: {key}")

    def test_the_vectors_views_with_image_effects_are_the_single_envs(self):
        # On two threads a vector draws each effect's next particles and clouds ahead, on any
        # thread, and with few environments renders its views in bands: the views must still
        # be the single env's, which does neither, byte for byte. 8 environments step whole
        # (the queue's two flights of a set, flown four times over).
        for num_envs in (2, 8):
            for effect in ("rain", "snow", "fog", "cutout", "bright", "combined"):
                self._views_equal_the_single_envs(num_envs, effect)

    def _views_equal_the_single_envs(self, num_envs, effect):
        vec = uavnav.make_vec_env(DATASET, "quick", num_envs=num_envs, threads=2, set=effect)
        obs, infos = vec.reset(seed=3)
        flights = [int(i) for i in infos["flight_id"]]
        headings = np.array([[40.0 + 70.0 * i] for i in range(num_envs)])
        seen = [[np.array(obs["frames"][i, -1])] for i in range(num_envs)]
        over = np.zeros(num_envs, bool)
        for _ in range(30):
            obs, _, terminated, truncated, infos = vec.step(headings)
            over |= terminated | truncated
            for i in np.flatnonzero(~over):
                seen[i].append(np.array(obs["frames"][i, -1]))
        single = uavnav.make_env(DATASET, "quick", set=effect)
        for i, flight in enumerate(flights):
            first, info = single.reset(seed=3, options={"flight": flight})
            self.assertIsNotNone(info["effect"], f"{effect}: flight {flight} has an effect")
            views = [first["frames"][-1]]
            while len(views) < len(seen[i]):
                step, _, terminated, truncated, _ = single.step(headings[i])
                self.assertFalse(terminated or truncated)
                views.append(step["frames"][-1])
            for t, (a, b) in enumerate(zip(seen[i], views)):
                np.testing.assert_array_equal(a, b, err_msg=f"{num_envs} envs, {effect}: flight {flight}, step {t}")

    def test_vector_arrays_are_views_until_the_next_step_or_copies(self):
        for copy in (False, True):
            vec = uavnav.make_vec_env(DATASET, "quick", num_envs=2, copy=copy)
            obs, _ = vec.reset(seed=1)
            kept = np.array(obs["frames"])
            after, *_ = vec.step(np.zeros((2, 1)))
            self.assertEqual(np.shares_memory(obs["end_frame"], after["end_frame"]), not copy)
            self.assertFalse(np.shares_memory(obs["frames"], kept))
            np.testing.assert_array_equal(after["frames"][:, :-1], kept[:, 1:], err_msg="the window moved by one")
        with self.assertRaisesRegex(ValueError, r"expected 2 row\(s\) of 1 number"):
            vec.step(np.zeros(3))

    def test_the_single_envs_observations_hold_after_later_steps_and_flights(self):
        # Two whole flights: every observation kept is at the end what it was when returned.
        env = uavnav.make_env(DATASET, "quick")
        kept, copies = [], []
        for flight in env.flight_ids()[:2]:
            obs, _ = env.reset(seed=4, options={"flight": flight})
            done = False
            while True:
                kept.append(obs)
                copies.append({key: np.array(value) for key, value in obs.items()})
                if done:
                    break
                obs, _, terminated, truncated, _ = env.step(np.array([20.0]))
                done = terminated or truncated
        for t, (a, b) in enumerate(zip(kept, copies)):
            for key in b:
                np.testing.assert_array_equal(a[key], b[key], err_msg=f"observation {t}: {key}")
        # Each is its caller's: writing one changes no other.
        kept[0]["frames"][...] = 7
        np.testing.assert_array_equal(kept[1]["frames"], copies[1]["frames"])

    def test_the_single_env_without_copies_sees_what_the_default_sees(self):
        # The flight of the vector test above, long enough to wrap the frame window, to its end.
        fresh, views = uavnav.make_env(DATASET, "quick"), uavnav.make_env(DATASET, "quick", copy=False)
        flight = fresh.flight_ids()[0]
        (obs_a, info_a), (obs_b, info_b) = (env.reset(seed=4, options={"flight": flight}) for env in (fresh, views))
        steps, shared, done = 0, 0, False
        while True:
            for key in obs_a:
                np.testing.assert_array_equal(obs_a[key], obs_b[key], err_msg=f"step {steps}: {key}")
            self.assertEqual(sorted(info_a), sorted(info_b))
            for key, value in info_a.items():
                if isinstance(value, np.ndarray):
                    np.testing.assert_array_equal(value, info_b[key], err_msg=f"step {steps}: info {key}")
                elif key == "record":  # its timings differ
                    self.assertEqual({k: value.get(k) for k in IDENTITY}, {k: info_b[key].get(k) for k in IDENTITY})
                else:
                    self.assertEqual(value, info_b[key], f"step {steps}: info {key}")
            if done:
                break
            kept = obs_b["end_frame"]
            obs_a, _, terminated, truncated, info_a = fresh.step(np.array([20.0]))
            obs_b, _, *ends, info_b = views.step(np.array([20.0]))
            self.assertEqual([terminated, truncated], ends)
            shared += np.shares_memory(kept, obs_b["end_frame"])
            done, steps = terminated or truncated, steps + 1
        self.assertGreater(steps, 3 * 4 * 5, "the flight is long enough to wrap the window")
        self.assertEqual(shared, steps, "without copies the end frame is one array, a view")

    def test_train_routes_are_benchs_train_routes(self):
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "bench"
            subprocess.run([str(BINARY), "bench", "--dataset", str(DATASET), "--scenario", "quick", "--routes", "train",
                            "--model", "oracle", "--out", str(out)], check=True, stdout=subprocess.DEVNULL)
            results = json.loads((out / "results.json").read_text())
        self.assertEqual(results["dataset"]["routes"], "train")
        train = uavnav.make_env(DATASET, "quick", routes="train")
        test = uavnav.make_env(DATASET, "quick")
        for bench in results["flights"]:
            _, info = train.reset(seed=results["scenario"]["seed"], options={"flight": bench["flight_id"]})
            briefing = info["briefing"]
            self.assertEqual((briefing["route_id"], briefing["end"]), (bench["route_id"], bench["end"]),
                             f"flight {bench['flight_id']}")
        routes = lambda env: {env.reset(options={"flight": i})[1]["briefing"]["route_id"] for i in env.flight_ids()}
        self.assertFalse(routes(train) & routes(test), "no test route among the train routes")

    def test_bad_input_is_refused_with_the_reason(self):
        with self.assertRaisesRegex(ValueError, 'routes "validation"'):
            uavnav.make_env(DATASET, "quick", routes="validation")
        with self.assertRaisesRegex(ValueError, 'no set "nope"'):
            uavnav.make_env(DATASET, "quick", set="nope")
        with self.assertRaisesRegex(RuntimeError, "manifest"):
            uavnav.make_env(DATASET / "missing", "quick")
        env = uavnav.make_env(DATASET, "quick")
        with self.assertRaisesRegex(ValueError, "reset first"):
            env.step(np.array([0.0]))
        env.reset(seed=0)
        with self.assertRaisesRegex(ValueError, "non-finite"):
            env.step(np.array([np.nan]))
        env.step(np.array([0.0]))  # a refused action leaves the flight as it was


if __name__ == "__main__":
    unittest.main()
