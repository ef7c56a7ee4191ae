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

The simulator writes what the flights see into arrays it allocates once; a step copies only
the newest view of each flight. :class:`FlightEnv` returns arrays of its own at every step, as
Gymnasium asks of an ``Env`` (or views written in place, with ``copy=False``). :class:`FlightVectorEnv` returns NumPy views
of them, which hold until its next ``step`` or ``reset`` (copy what you keep), or copies with
``copy=True``.
"""

from __future__ import annotations

import json
from typing import Optional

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


class _Shared:
    """The native environments and NumPy views of the arrays they write their observations
    into, made once. ``frames`` is ``(n, window, H, W, 3)``: an observation's K views are K
    consecutive slots of it, from the offset each reset and step return."""

    def __init__(self, options: dict, num_envs: int, action: str, threads, candidates: Optional[int],
                 lasting: bool = False):
        self.native = _native.NativeVecEnv(options, num_envs, action, threads, lasting)
        self.scenario = json.loads(self.native.scenario_json())
        self.k = k = int(self.scenario["history_frames"])
        self.shape = h, w = tuple(self.native.frame_shape())
        self.full = self.scenario.get("track", "full") == "full"
        n, c = num_envs, candidates or 0
        raw = self.native.buffers()

        def view(name, dtype, *shape):
            return np.frombuffer(raw[name], dtype).reshape((n,) + shape)

        # Lasting views are made at each reset and step (native.strips()), never held here: a
        # view held here would keep the native side from reusing the strip under it.
        self.frames = None if lasting else view("frames", np.uint8, self.native.window(), h, w, 3)
        self.obs = {
            "frame_mask": view("frame_mask", np.int8, k),
            "frame_steps": view("frame_steps", np.int64, k),
            "positions_dr": view("positions_dr", np.float64, k, 2),
            "headings_deg": view("headings_deg", np.float64, k),
            "step": view("step", np.int64),
        }
        if not lasting:
            self.obs["end_frame"] = view("end_frame", np.uint8, h, w, 3)
        if self.full:
            self.obs["start"] = view("start", np.float64, 2)
            self.obs["end"] = view("end", np.float64, 2)
        if c:
            self.obs["candidates"] = view("candidates", np.uint8, c, h, w, 3)
            self.obs["candidate_positions"] = view("candidate_positions", np.float64, c, 2)
            self.obs["candidate_headings_deg"] = view("candidate_headings_deg", np.float64, c)
        self.set = np.full(n, "", dtype=object)
        self.effect = np.full(n, None, dtype=object)
        self.info = {
            "flight_id": view("flight_id", np.int64),
            "set": self.set,
            "trial": view("trial", np.int64),
            "position": view("position", np.float64, 2),
            "position_dr_abs": view("position_dr_abs", np.float64, 2),
            "distance_to_end_m": view("distance_to_end_m", np.float64),
            "altitude_m": view("altitude_m", np.float64),
            "effect": self.effect,
        }
        self.active = view("active", np.bool_)
        self.reward = view("reward", np.float64)
        self.terminated = view("terminated", np.bool_)
        self.truncated = view("truncated", np.bool_)
        self.action = view("action", np.float64, 1 if action == "heading" else 2)
        self._action_flat = self.action.reshape(-1)

    def label(self, which):
        """Reads the set and image effect of the flights just started in ``which``."""
        for i in which:
            self.set[i], self.effect[i] = self.native.labels(int(i))

    def put_action(self, actions):
        if type(actions) is np.ndarray and actions.size == self._action_flat.size and actions.dtype.kind in "fiu":
            # The common case, a float array of the right size, without np.reshape's cost.
            self._action_flat[:] = actions.reshape(-1)
            return
        try:
            self.action[...] = np.reshape(actions, self.action.shape)
        except (ValueError, TypeError):
            rows, per = self.action.shape
            raise ValueError(f"actions of shape {np.shape(actions)}: expected {rows} row(s) of {per} number(s) "
                             f"({'a heading' if per == 1 else 'a position x, y'})") from None


def _fresh(obs: dict, info: dict):
    """Copies of every array of an observation and an info."""
    return ({key: np.array(value) for key, value in obs.items()},
            {key: np.array(value) if isinstance(value, np.ndarray) else value for key, value in info.items()})


class FlightEnv(gym.Env):
    """One flight at a time of a scenario over a dataset's test routes (see the module doc), or
    with ``routes="train"`` over its train routes (``bench --routes train``: what a participants'
    release holds).

    ``reset(seed=s)`` flies with scenario seed ``s`` (as ``bench --seed s``) and starts again
    from the first flight; ``reset(options={"flight": i})`` flies ``bench``'s flight ``i``; a
    plain ``reset()`` takes the next flight in turn.

    Every step returns arrays of its own, as Gymnasium asks of an ``Env`` (its checker tests
    it): the native side writes the K views and the end frame (about 1 MB at 320x180) whole,
    with the GIL released, into arrays no earlier observation holds, taken in turns from a few
    it keeps, so the memory is warm and never a new allocation's. ``copy=False`` skips even
    that: the observation and the info's arrays are then views of arrays the simulator writes
    in place, as :class:`FlightVectorEnv`'s, which hold until the next ``step`` or ``reset``
    (copy what you keep). Gymnasium's checker refuses such an env.
    """

    metadata = {"render_modes": ["rgb_array"]}

    def __init__(self, dataset, scenario="default", *, set=None, seed=None, track=None, action="heading",
                 candidates=None, map=None, routes="test", verify=True, arrival_bonus=10.0, render_mode=None,
                 copy=True):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode {render_mode!r}: only 'rgb_array' is offered")
        self._copy = bool(copy)
        self._shared = _Shared(_options(dataset, scenario, set, seed, track, candidates, map, routes, verify,
                                        arrival_bonus), 1, action, 1, candidates, lasting=self._copy)
        self._native = self._shared.native
        self.scenario = self._shared.scenario
        self._shape = self._shared.shape
        self.observation_space, self.action_space = _spaces(self.scenario, self._shape, candidates, action)
        self.render_mode = render_mode
        s = self._shared
        self._obs_row = {key: value[0] for key, value in s.obs.items()}
        self._obs_row["step"] = s.obs["step"][0:1].reshape(())
        self._slot = 0
        self._done = False
        self._last: Optional[dict] = None

    def flight_ids(self) -> list:
        """``bench``'s ids of the flights this environment flies, in order."""
        return self._native.flight_ids()

    def _observe(self, ended=False):
        s, (h, w) = self._shared, self._shape
        if not self._copy:
            obs = dict(self._obs_row)
            obs["frames"] = s.frames[0, self._slot:self._slot + s.k]
            info = {"flight_id": int(s.info["flight_id"][0]), "set": s.set[0], "trial": int(s.info["trial"][0]),
                    "position": s.info["position"][0], "position_dr_abs": s.info["position_dr_abs"][0],
                    "distance_to_end_m": float(s.info["distance_to_end_m"][0]),
                    "altitude_m": float(s.info["altitude_m"][0]), "effect": s.effect[0]}
            return obs, info
        if ended:
            # A flight that ended renders nothing: its last views repeat, in new arrays.
            frames, end_frame = np.array(self._last["frames"]), np.array(self._last["end_frame"])
        else:
            # Arrays the native side just wrote whole and holds no other view of.
            strip, end_strip = self._native.strips()
            frames = np.frombuffer(strip, np.uint8).reshape(s.k, h, w, 3)
            end_frame = np.frombuffer(end_strip, np.uint8).reshape(h, w, 3)
        obs = {key: np.array(value) for key, value in self._obs_row.items()}
        obs["frames"], obs["end_frame"] = frames, end_frame
        info = {"flight_id": int(s.info["flight_id"][0]), "set": s.set[0], "trial": int(s.info["trial"][0]),
                "position": np.array(s.info["position"][0]),
                "position_dr_abs": np.array(s.info["position_dr_abs"][0]),
                "distance_to_end_m": float(s.info["distance_to_end_m"][0]),
                "altitude_m": float(s.info["altitude_m"][0]), "effect": s.effect[0]}
        return obs, info

    def reset(self, *, seed: Optional[int] = None, options: Optional[dict] = None):
        super().reset(seed=seed)
        flight = None if options is None else options.get("flight")
        self._slot = self._native.reset(None if seed is None else [int(seed)],
                                        None if flight is None else [int(flight)])
        self._done = False
        self._shared.label([0])
        obs, info = self._observe()
        info["briefing"] = json.loads(self._native.briefing_json(0))
        self._last = obs
        return obs, info

    def step(self, action):
        if self._done:
            raise ValueError("no flight in progress: call reset first (the last flight is over)")
        s = self._shared
        s.put_action(action)
        self._slot, _ = self._native.advance()
        reward, terminated, truncated = float(s.reward[0]), bool(s.terminated[0]), bool(s.truncated[0])
        obs, info = self._observe(ended=terminated or truncated)
        if terminated or truncated:
            self._done = True
            record = json.loads(self._native.record_json(0))
            end, p = record["end"], record["track_true"][-1]
            info.update(position=np.asarray(p, np.float64),
                        position_dr_abs=np.asarray(record["track_dr"][-1], np.float64),
                        distance_to_end_m=float(np.hypot(p[0] - end[0], p[1] - end[1])), record=record)
        self._last = obs
        return obs, reward, terminated, truncated, info

    def render(self):
        if self._last is None:
            return None
        return np.array(self._last["frames"][-1])


class FlightVectorEnv(VectorEnv):
    """``num_envs`` flights stepped together in Rust threads with the GIL released, over one
    shared world. The scenario's flights are one queue, flown in order, each once, then again
    from the first: a reset gives environment ``i`` the ``i``-th next flight, and an environment
    whose flight ended takes the next one (by environment index when several end together).
    Which environment flies a flight changes nothing in it. Autoreset is Gymnasium's default (next step): the step after an environment's flight
    ends resets it and returns its first observation, with zero reward; on the step a flight
    ends, its row repeats its last view and ``infos["record"][i]`` holds its record. Each
    environment resets on its own: the others step on in the same call.

    ``reset(seed=s)`` sets scenario seed ``s`` for every environment (a list gives one per
    environment): as in :class:`FlightEnv`, the seed is ``bench``'s, not a per-env stream.

    The observations and infos are NumPy views of arrays the simulator writes in place, one
    allocation for the environment's life; they hold until the next ``step`` or ``reset``.
    Copy what you keep (``buffer[t] = obs[key]`` does), or pass ``copy=True`` (Gymnasium's
    vector-env keyword) for fresh arrays at every step.
    """

    metadata = {"render_modes": [], "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, dataset, scenario="default", num_envs=2, *, set=None, seed=None, track=None,
                 action="heading", candidates=None, map=None, routes="test", verify=True, arrival_bonus=10.0,
                 threads=None, copy=False):
        self._shared = _Shared(_options(dataset, scenario, set, seed, track, candidates, map, routes, verify,
                                        arrival_bonus), num_envs, action, threads, candidates)
        self._native = self._shared.native
        self.num_envs = num_envs
        self.scenario = self._shared.scenario
        self._shape = self._shared.shape
        self.single_observation_space, self.single_action_space = _spaces(
            self.scenario, self._shape, candidates, action)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self._copy = copy
        s = self._shared
        self._infos = dict(s.info)
        self._infos.update({"_" + key: s.active for key in s.info})
        self._slot = 0
        # Which environments' flights ended at the last step (None: none did).
        self._done: Optional[np.ndarray] = None

    def flight_ids(self) -> list:
        """``bench``'s ids of the flights, in the order the environments take them."""
        return self._native.flight_ids()

    def _observe(self):
        s = self._shared
        obs = dict(s.obs)
        obs["frames"] = s.frames[:, self._slot:self._slot + s.k]
        infos = dict(self._infos)
        return _fresh(obs, infos) if self._copy else (obs, infos)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        if seed is None:
            seeds = None
        elif isinstance(seed, (list, tuple)):
            seeds = [None if s is None else int(s) for s in seed]
        else:
            seeds = [int(seed)] * self.num_envs
        self._slot = self._native.reset(seeds)
        self._shared.label(range(self.num_envs))
        self._done = None
        return self._observe()

    def step(self, actions):
        s = self._shared
        s.put_action(actions)
        restarted = self._done
        self._slot, ended = self._native.advance()
        rewards, terminated, truncated = s.reward.copy(), s.terminated.copy(), s.truncated.copy()
        if restarted is not None:
            s.label(np.flatnonzero(restarted))
        obs, infos = self._observe()
        self._done = None
        if ended:
            self._done = terminated | truncated
            # One object array, not Gymnasium's nested-dict form of a dict value: a record is
            # read whole (infos["record"][i]), masked by infos["_record"].
            records = np.full(self.num_envs, None, dtype=object)
            for i in np.flatnonzero(self._done):
                records[i] = json.loads(self._native.record_json(int(i)))
            infos["record"], infos["_record"] = records, self._done.copy()
        return obs, rewards, terminated, truncated, infos


def make_env(dataset, scenario="default", **kwargs) -> FlightEnv:
    """A :class:`FlightEnv` over ``dataset`` (a folder built by ``uavnav build``) flying
    ``scenario`` (a built-in name or a scenario file); keywords as :class:`FlightEnv`."""
    return FlightEnv(dataset, scenario, **kwargs)


def make_vec_env(dataset, scenario="default", num_envs=2, **kwargs) -> FlightVectorEnv:
    """A :class:`FlightVectorEnv` of ``num_envs`` flights stepped in Rust threads."""
    return FlightVectorEnv(dataset, scenario, num_envs, **kwargs)
