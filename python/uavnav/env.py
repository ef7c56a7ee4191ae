"""Gymnasium environments on the uavnav simulator.

A flight of :func:`make_env` is a flight of ``uavnav bench``: the same scenario, seed and
flight id give the same start jitter, wind, altitude draws and image effects, and the same
actions give the same track, bit for bit. The native module steps the flight; this module
only shapes what it returns into Gymnasium's spaces.

Observation (a ``Dict``), what a ``process:`` policy receives at a step:

- ``frames``: ``(K, H, W, 3) uint8``, the last K views, oldest first, the current one last;
  slots before the first view of a young flight are zero and ``frame_mask`` is 0 there.
- ``frame_mask``: ``(K,) int8``; ``frame_steps``: ``(K,) int64`` (-1 where empty).
- ``positions_dr``: ``(K, 2) float64``, the dead-reckoned position of each view (start plus
  the commanded moves; on the ``paper`` track relative to the start), map metres.
- ``headings_deg``: ``(K,) float64``, the commanded heading each view faced, degrees
  counter-clockwise from east.
- ``step``: ``() int64``; ``end_frame``: ``(H, W, 3) uint8``, the view at the end point.
- on the ``full`` track, ``start`` and ``end``: ``(2,) float64`` map metres (the planned route
  and the CRS, which vary in length, are in the reset's ``info["briefing"]``).
- with ``candidates=N``: ``candidates`` ``(N, H, W, 3) uint8``, ``candidate_positions``
  ``(N, 2)`` and ``candidate_headings_deg`` ``(N,)``.

Action: a heading, ``Box(-180, 180, (1,))`` degrees counter-clockwise from east (any finite
value is wrapped), or with ``action="position"`` a position estimate ``(x, y)`` in map
metres, which the simulator turns into a heading along the planned route, as in ``bench``.

Reward: the progress of the true position along the planned route in steps (the change of
its projection on the route, divided by the step length; negative when flying back), plus
``arrival_bonus`` (10) on the step that arrives. ``terminated`` on arrival; ``truncated`` at
the scenario's step limit or when the view leaves the map. The simulator renders no view
after a flight ends, so the last observation of a flight repeats its last view.

``info``: ``flight_id``, ``set``, ``trial``, ``position`` (true, map metres),
``position_dr_abs``, ``distance_to_end_m``, ``altitude_m``, ``effect``; at reset also
``briefing`` (the ``process`` protocol's reset message); when a flight ends, ``record``: the
flight as ``bench`` writes it in ``results.json`` (termination, tracks, headings), from which
the paper's metrics are computed.
"""

from __future__ import annotations

import json
from typing import Any, Optional

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from . import _native

__all__ = ["FlightEnv", "FlightVectorEnv", "make_env", "make_vec_env"]



def _spaces(scenario: dict, frame_shape: tuple, candidates: Optional[int], action: str):
    k = int(scenario["history_frames"])
    h, w = frame_shape
    limit = int(scenario["max_steps"])
    inf = np.inf
    obs = {
        "frames": spaces.Box(0, 255, (k, h, w, 3), np.uint8),
        "frame_mask": spaces.MultiBinary(k),
        "frame_steps": spaces.Box(-1, limit, (k,), np.int64),
        "positions_dr": spaces.Box(-inf, inf, (k, 2), np.float64),
        "headings_deg": spaces.Box(-180.0, 180.0, (k,), np.float64),
        "step": spaces.Box(0, limit, (), np.int64),
        "end_frame": spaces.Box(0, 255, (h, w, 3), np.uint8),
    }
    if scenario.get("track", "full") == "full":
        obs["start"] = spaces.Box(-inf, inf, (2,), np.float64)
        obs["end"] = spaces.Box(-inf, inf, (2,), np.float64)
    if candidates:
        obs["candidates"] = spaces.Box(0, 255, (candidates, h, w, 3), np.uint8)
        obs["candidate_positions"] = spaces.Box(-inf, inf, (candidates, 2), np.float64)
        obs["candidate_headings_deg"] = spaces.Box(-inf, inf, (candidates,), np.float64)
    if action == "heading":
        act = spaces.Box(-180.0, 180.0, (1,), np.float64)
    elif action == "position":
        act = spaces.Box(-inf, inf, (2,), np.float64)
    else:
        raise ValueError(f"unknown action {action!r}: expected 'heading' or 'position'")
    return spaces.Dict(obs), act


def _options(dataset, scenario, set, seed, track, candidates, map, routes, verify, arrival_bonus) -> dict:
    """What the native module opens an environment from."""
    return {"dataset": str(dataset), "scenario": scenario, "set": set, "seed": seed, "track": track,
            "candidates": candidates, "map": None if map is None else str(map), "routes": routes,
            "verify": verify, "arrival_bonus": arrival_bonus}


def _assemble(frames, ends, small, n, k, shape, start, end, candidates):
    """The batch of ``n`` observations and its infos (Gymnasium's vector form, each key with a
    ``_key`` mask), from the native module's buffers: ``frames`` and ``ends`` raw bytes,
    ``small`` its flat arrays, ``start`` and ``end`` ``(n, 2)`` or None, ``candidates`` a
    function of the environment index giving its candidate set, or None."""
    h, w = shape
    count = np.frombuffer(small["frame_count"], np.int64)
    batch = {
        "frames": np.frombuffer(frames, np.uint8).reshape((n, k, h, w, 3)),
        "frame_mask": (np.arange(k)[None, :] >= (k - count)[:, None]).astype(np.int8),
        "frame_steps": np.frombuffer(small["frame_steps"], np.int64).reshape(n, k),
        "positions_dr": np.frombuffer(small["positions_dr"], np.float64).reshape(n, k, 2),
        "headings_deg": np.frombuffer(small["headings_deg"], np.float64).reshape(n, k),
        "step": np.frombuffer(small["step"], np.int64),
        "end_frame": np.frombuffer(ends, np.uint8).reshape((n, h, w, 3)),
    }
    if start is not None:
        batch["start"], batch["end"] = start.copy(), end.copy()
    active = np.asarray(small["active"], bool)
    if candidates is not None:
        c = None
        rows = {}
        for i in np.flatnonzero(active):
            raw, where, facing = candidates(i)
            c = len(where)
            rows[i] = (np.frombuffer(raw, np.uint8).reshape((c, h, w, 3)), where, facing)
        c = c or 1
        images = np.zeros((n, c, h, w, 3), np.uint8)
        positions, headings = np.zeros((n, c, 2)), np.zeros((n, c))
        for i, (image, where, facing) in rows.items():
            images[i], positions[i], headings[i] = image, where, facing
        batch["candidates"], batch["candidate_positions"], batch["candidate_headings_deg"] = \
            images, positions, headings
    infos = {
        "flight_id": np.frombuffer(small["flight_id"], np.int64),
        "set": np.asarray(small["set"], object),
        "trial": np.frombuffer(small["trial"], np.int64),
        "position": np.frombuffer(small["position"], np.float64).reshape(n, 2),
        "position_dr_abs": np.frombuffer(small["position_dr_abs"], np.float64).reshape(n, 2),
        "distance_to_end_m": np.frombuffer(small["distance_to_end_m"], np.float64),
        "altitude_m": np.frombuffer(small["altitude_m"], np.float64),
        "effect": np.asarray(small["effect"], object),
    }
    for key in list(infos):
        infos["_" + key] = active
    return batch, infos, active


_NUMBERS = ("flight_id", "trial", "distance_to_end_m", "altitude_m")


def _row(batch: dict, infos: dict):
    """The observation and info of a batch of one (the single environment's)."""
    obs = {key: value[0] for key, value in batch.items()}
    obs["step"] = np.asarray(obs["step"])
    info = {key: value[0] for key, value in infos.items() if key[0] != "_"}
    for key in _NUMBERS:
        info[key] = info[key].item()
    return obs, info


def _action(action) -> list:
    return [float(v) for v in np.asarray(action, dtype=np.float64).reshape(-1)]


class FlightEnv(gym.Env):
    """One flight at a time of a scenario over a dataset's test routes (see the module doc), or
    with ``routes="train"`` over its train routes (``bench --routes train``: what a participants'
    release holds).

    ``reset(seed=s)`` flies with scenario seed ``s`` (as ``bench --seed s``) and starts again
    from the first flight; ``reset(options={"flight": i})`` flies ``bench``'s flight ``i``; a
    plain ``reset()`` takes the next flight in turn.
    """

    metadata = {"render_modes": ["rgb_array"]}

    def __init__(self, dataset, scenario="default", *, set=None, seed=None, track=None, action="heading",
                 candidates=None, map=None, routes="test", verify=True, arrival_bonus=10.0, render_mode=None):
        self._native = _native.NativeEnv(
            _options(dataset, scenario, set, seed, track, candidates, map, routes, verify, arrival_bonus))
        self.scenario = json.loads(self._native.scenario_json())
        self._shape = self._native.frame_shape()
        self._kind = action
        self._full = self.scenario.get("track", "full") == "full"
        self._candidates = candidates
        self.observation_space, self.action_space = _spaces(self.scenario, self._shape, candidates, action)
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode {render_mode!r}: only 'rgb_array' is offered")
        self.render_mode = render_mode
        self._end_frame: Optional[bytes] = None
        self._start = self._end = None
        self._last: Optional[dict] = None

    def flight_ids(self) -> list:
        """``bench``'s ids of the flights this environment flies, in order."""
        return self._native.flight_ids()

    def _observe(self):
        frames, small = self._native.observe()
        k = int(self.scenario["history_frames"])
        candidates = (lambda i: self._native.candidates()) if self._candidates else None
        # A fresh copy of the end frame: Gymnasium's users keep observations.
        batch, infos, _ = _assemble(frames, bytearray(self._end_frame), small, 1, k, self._shape, self._start,
                                    self._end, candidates)
        return _row(batch, infos)

    def reset(self, *, seed: Optional[int] = None, options: Optional[dict] = None):
        super().reset(seed=seed)
        flight = None if options is None else options.get("flight")
        self._native.reset(seed, flight)
        briefing = json.loads(self._native.briefing_json())
        self._end_frame = bytes(self._native.end_frame())
        if self._full:
            self._start = np.asarray([briefing["start"]], np.float64)
            self._end = np.asarray([briefing["end"]], np.float64)
        obs, info = self._observe()
        info["briefing"] = briefing
        self._last = obs
        return obs, info

    def step(self, action):
        reward, terminated, truncated = self._native.step(self._kind, _action(action))
        if terminated or truncated:
            obs, info = {key: np.array(value) for key, value in self._last.items()}, {}
            record = json.loads(self._native.record_json())
            info.update(flight_id=record["flight_id"], set=record["set"], trial=record["trial"],
                        position=np.asarray(record["track_true"][-1], np.float64),
                        position_dr_abs=np.asarray(record["track_dr"][-1], np.float64), record=record)
            end = record["end"]
            p = record["track_true"][-1]
            info["distance_to_end_m"] = float(np.hypot(p[0] - end[0], p[1] - end[1]))
        else:
            obs, info = self._observe()
            self._last = obs
        return obs, float(reward), bool(terminated), bool(truncated), info

    def render(self):
        if self._last is None:
            return None
        return np.array(self._last["frames"][-1])


class FlightVectorEnv(VectorEnv):
    """``num_envs`` flights stepped together in Rust threads with the GIL released, over one
    shared world. Environment ``i`` flies flights ``i, i + num_envs, ...`` of the scenario in
    turn. Autoreset is Gymnasium's default (next step): the step after an environment's flight
    ends resets it and returns its first observation, with zero reward; on the step a flight
    ends, its row repeats its last view and ``infos["record"][i]`` holds its record.

    ``reset(seed=s)`` sets scenario seed ``s`` for every environment (a list gives one per
    environment): as in :class:`FlightEnv`, the seed is ``bench``'s, not a per-env stream.
    """

    metadata = {"render_modes": [], "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, dataset, scenario="default", num_envs=2, *, set=None, seed=None, track=None,
                 action="heading", candidates=None, map=None, routes="test", verify=True, arrival_bonus=10.0,
                 threads=None):
        self._native = _native.NativeVecEnv(
            _options(dataset, scenario, set, seed, track, candidates, map, routes, verify, arrival_bonus), num_envs,
            threads)
        self.num_envs = num_envs
        self.scenario = json.loads(self._native.scenario_json())
        self._shape = self._native.frame_shape()
        self._kind = action
        self._full = self.scenario.get("track", "full") == "full"
        self._candidates = candidates
        self.single_observation_space, self.single_action_space = _spaces(
            self.scenario, self._shape, candidates, action)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self._start = np.zeros((num_envs, 2), np.float64)
        self._end = np.zeros((num_envs, 2), np.float64)
        self._done = np.zeros(num_envs, dtype=bool)
        self._last: Optional[dict] = None

    def _brief(self, which):
        for i in which:
            briefing = json.loads(self._native.briefing_json(i))
            if self._full:
                self._start[i], self._end[i] = briefing["start"], briefing["end"]

    def _observe(self, frames, ends, small):
        """The batch; an environment whose flight just ended keeps its last row (the flight
        renders no view after its end)."""
        k = int(self.scenario["history_frames"])
        start, end = (self._start, self._end) if self._full else (None, None)
        candidates = self._native.candidates if self._candidates else None
        batch, infos, active = _assemble(frames, ends, small, self.num_envs, k, self._shape, start, end, candidates)
        if not active.all() and self._last is not None:
            for key, value in batch.items():
                value[~active] = self._last[key][~active]
        return batch, infos

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        if seed is None:
            seeds = None
        elif isinstance(seed, (list, tuple)):
            seeds = [None if s is None else int(s) for s in seed]
        else:
            seeds = [int(seed)] * self.num_envs
        self._native.reset(None, seeds)
        self._brief(range(self.num_envs))
        self._last = None
        _, frames, ends, small = self._native.advance(self._kind, [], [], [])
        batch, infos = self._observe(frames, ends, small)
        self._done[:] = False
        self._last = batch
        return batch, infos

    def step(self, actions):
        actions = np.asarray(actions, dtype=np.float64).reshape(self.num_envs, -1)
        rewards = np.zeros(self.num_envs, np.float64)
        terminated = np.zeros(self.num_envs, bool)
        truncated = np.zeros(self.num_envs, bool)
        restart = np.flatnonzero(self._done).tolist()
        flying = np.flatnonzero(~self._done).tolist()
        # One object array, not Gymnasium's nested-dict form of a dict value: a record is read
        # whole (infos["record"][i]), masked by infos["_record"].
        records = np.full(self.num_envs, None, dtype=object)
        results, frames, ends, small = self._native.advance(self._kind, restart, flying, actions[flying].tolist())
        if restart:
            self._brief(restart)
        for i, (reward, term, trunc) in zip(flying, results):
            rewards[i], terminated[i], truncated[i] = reward, term, trunc
            if term or trunc:
                records[i] = json.loads(self._native.record_json(i))
        batch, infos = self._observe(frames, ends, small)
        ended = terminated | truncated
        if ended.any():
            infos["record"], infos["_record"] = records, ended
        self._done = ended
        self._last = batch
        return batch, rewards, terminated, truncated, infos


def make_env(dataset, scenario="default", **kwargs) -> FlightEnv:
    """A :class:`FlightEnv` over ``dataset`` (a folder built by ``uavnav build``) flying
    ``scenario`` (a built-in name or a scenario file); keywords as :class:`FlightEnv`."""
    return FlightEnv(dataset, scenario, **kwargs)


def make_vec_env(dataset, scenario="default", num_envs=2, **kwargs) -> FlightVectorEnv:
    """A :class:`FlightVectorEnv` of ``num_envs`` flights stepped in Rust threads."""
    return FlightVectorEnv(dataset, scenario, num_envs, **kwargs)
