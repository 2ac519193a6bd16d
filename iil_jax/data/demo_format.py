"""Demonstrations on disk: a documented, versioned format that scripted and human demos share.

A dataset is a directory with two files:

``metadata.json``
    ``{"format": "iil_jax.demos", "version": 1, "num_episodes": E, "num_steps": N,
    "obs": {mode: {"shape": [...], "dtype": "float32" | "uint8"}}, "action_dim": 7,
    "control_dt": 0.1, "source": "scripted_expert" | "human" | ..., "extras": [...], ...}``
    Any further keys (env / installer configs, seeds, dates, notes) are kept as they are.

``steps.npz`` (numpy, uncompressed), every step of every episode back to back:

==========================  ===================  =================================================
key                         shape, dtype         meaning
==========================  ===================  =================================================
``obs/<mode>``              (N, ...) per spec    observation the action was chosen from
``final_obs/<mode>``        (E, ...) per spec    observation after each episode's last step
``action``                  (N, 7) float32       executed action, in [-1, 1]
``reward``                  (N,) float32         reward of the step (1 at seating)
``terminated``              (N,) bool            the step ended the episode for good (success,
                                                 drop); only on an episode's last step
``truncated``               (N,) bool            the episode was cut (time limit, recording
                                                 stopped); only on an episode's last step
``intervened``              (N,) bool            the installer took over from a policy here: True
                                                 on takeover steps of shared rollouts, False
                                                 throughout a pure demonstration
``episode_start``           (E,) int64           index of each episode's first step
``episode_length``          (E,) int64           its number of steps (>= 1)
``extra/<name>``            (N,) any             optional per-step annotations (e.g. the expert's
                                                 phase); listed in ``metadata["extras"]``
==========================  ===================  =================================================

Observation modes follow the env's ``observation_spec()``: ``state`` (30,), ``privileged`` (41,)
and ``proprio`` (18,) float32; ``wrist`` / ``side`` (128, 128, 3) uint8 images in pixels mode.
A human-recorded set (e.g. SpaceMouse teleoperation) is written with `save` from per-episode
arrays and loads through exactly the same checks.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from iil_jax.data import replay

FORMAT = "iil_jax.demos"
VERSION = 1
METADATA_FILE = "metadata.json"
STEPS_FILE = "steps.npz"
OBS_DTYPES = ("float32", "uint8")
ACTION_DIM = 7
# actions are clipped to [-1, 1] by the env; allow float round-off from other recorders
ACTION_TOLERANCE = 1e-4


class DemoFormatError(ValueError):
    """A demonstration file does not follow the format; the message names the file and key."""


@dataclasses.dataclass(frozen=True)
class Episode:
    """One episode (host numpy). obs: {mode: (T, ...)}; final_obs: {mode: (...)}; action (T, 7);
    reward, terminated, truncated, intervened (T,); extras: {name: (T,)}."""

    obs: dict[str, np.ndarray]
    final_obs: dict[str, np.ndarray]
    action: np.ndarray
    reward: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    intervened: np.ndarray
    extras: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.action.shape[0])


@dataclasses.dataclass(frozen=True)
class DemoSet:
    """A loaded (validated) dataset: flat per-step arrays plus episode boundaries."""

    obs: dict[str, np.ndarray]  # {mode: (N, ...)}
    final_obs: dict[str, np.ndarray]  # {mode: (E, ...)}
    action: np.ndarray  # (N, 7) float32
    reward: np.ndarray  # (N,) float32
    terminated: np.ndarray  # (N,) bool
    truncated: np.ndarray  # (N,) bool
    intervened: np.ndarray  # (N,) bool
    episode_start: np.ndarray  # (E,) int64
    episode_length: np.ndarray  # (E,) int64
    extras: dict[str, np.ndarray]  # {name: (N,)}
    metadata: dict[str, Any]

    @property
    def num_episodes(self) -> int:
        return int(self.episode_length.shape[0])

    @property
    def num_steps(self) -> int:
        return int(self.action.shape[0])

    def episode(self, i: int) -> Episode:
        s = slice(int(self.episode_start[i]), int(self.episode_start[i] + self.episode_length[i]))
        return Episode(
            obs={k: v[s] for k, v in self.obs.items()},
            final_obs={k: v[i] for k, v in self.final_obs.items()},
            action=self.action[s],
            reward=self.reward[s],
            terminated=self.terminated[s],
            truncated=self.truncated[s],
            intervened=self.intervened[s],
            extras={k: v[s] for k, v in self.extras.items()},
        )

    def episodes(self) -> Iterator[Episode]:
        for i in range(self.num_episodes):
            yield self.episode(i)

    def next_obs(self) -> dict[str, np.ndarray]:
        """{mode: (N, ...)}: the observation after each step (the next step's, or the episode's
        final observation on its last step)."""
        last = self.episode_start + self.episode_length - 1
        out = {}
        for k, v in self.obs.items():
            nxt = np.concatenate([v[1:], v[:1]], axis=0)
            nxt[last] = self.final_obs[k]
            out[k] = nxt
        return out

    def to_transitions(self) -> dict[str, Any]:
        """All steps as one lockstep stream for `replay.insert_sequence`: every leaf
        (N, 1, ...) (time, env). Episodes follow each other; `next_observations` holds each
        step's successor observation (the buffer reads it where an episode ends)."""
        add = lambda a: a[:, None]
        return replay.transition(
            observations={k: add(v) for k, v in self.obs.items()},
            actions=add(self.action),
            rewards=add(self.reward),
            terminated=add(self.terminated),
            truncated=add(self.truncated),
            intervened=add(self.intervened),
            next_observations={k: add(v) for k, v in self.next_obs().items()},
        )


# ----------------------------------------------------------------------------- writing


def _spec_of(obs: Mapping[str, np.ndarray], leading: int) -> dict[str, dict[str, Any]]:
    return {k: {"shape": list(v.shape[leading:]), "dtype": str(v.dtype)} for k, v in obs.items()}


def save(
    path: str | Path,
    episodes: Sequence[Episode],
    metadata: Mapping[str, Any] | None = None,
    source: str = "scripted_expert",
) -> Path:
    """Writes `episodes` as a dataset directory `path` (created). Validates what it writes by
    loading it back. Returns the directory."""
    if not episodes:
        raise DemoFormatError(f"{path}: no episodes to save")
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    modes = sorted(episodes[0].obs)
    extras = sorted(episodes[0].extras)
    lengths = np.array([len(e) for e in episodes], np.int64)
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
    cat = lambda get: np.concatenate([get(e) for e in episodes], axis=0)
    arrays: dict[str, np.ndarray] = {}
    for k in modes:
        arrays[f"obs/{k}"] = cat(lambda e, k=k: e.obs[k])
        arrays[f"final_obs/{k}"] = np.stack([e.final_obs[k] for e in episodes])
    arrays["action"] = cat(lambda e: e.action).astype(np.float32)
    arrays["reward"] = cat(lambda e: e.reward).astype(np.float32)
    for k in ("terminated", "truncated", "intervened"):
        arrays[k] = cat(lambda e, k=k: getattr(e, k)).astype(bool)
    arrays["episode_start"] = starts
    arrays["episode_length"] = lengths
    for k in extras:
        arrays[f"extra/{k}"] = cat(lambda e, k=k: e.extras[k])
    meta = dict(metadata or {})
    meta.update(
        {
            "format": FORMAT,
            "version": VERSION,
            "source": meta.get("source", source),
            "num_episodes": len(episodes),
            "num_steps": int(lengths.sum()),
            "obs": _spec_of({k: arrays[f"obs/{k}"] for k in modes}, 1),
            "action_dim": ACTION_DIM,
            "extras": extras,
        }
    )
    np.savez(path / STEPS_FILE, **arrays)
    with open(path / METADATA_FILE, "w") as f:
        json.dump(meta, f, indent=2, sort_keys=True, default=_json_default)
    load(path)  # never leave a file behind that the loader would reject
    return path


def _json_default(x: Any) -> Any:
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    if dataclasses.is_dataclass(x):
        return dataclasses.asdict(x)
    return str(x)


# ----------------------------------------------------------------------------- reading


def _fail(where: str, msg: str) -> DemoFormatError:
    return DemoFormatError(f"{where}: {msg}")


def _check(where: str, key: str, arr: np.ndarray, shape: tuple, dtype: str) -> None:
    if str(arr.dtype) != dtype:
        raise _fail(where, f"{key!r} has dtype {arr.dtype}, expected {dtype}")
    if tuple(arr.shape) != tuple(shape):
        raise _fail(where, f"{key!r} has shape {tuple(arr.shape)}, expected {tuple(shape)}")


def _read_metadata(path: Path, obs_spec: Mapping[str, tuple] | None) -> dict[str, Any]:
    """The checked ``metadata.json`` of the dataset at `path` (see `load`)."""
    path = Path(path)
    meta_file, steps_file = path / METADATA_FILE, path / STEPS_FILE
    if not path.is_dir():
        raise _fail(str(path), "not a demo directory (expected metadata.json and steps.npz in it)")
    for f in (meta_file, steps_file):
        if not f.is_file():
            raise _fail(str(f), "missing")
    try:
        with open(meta_file) as fh:
            meta = json.load(fh)
    except json.JSONDecodeError as e:
        raise _fail(str(meta_file), f"not valid JSON ({e})") from e
    where = str(meta_file)
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        got = meta.get("format") if isinstance(meta, dict) else type(meta).__name__
        raise _fail(where, f"'format' is {got!r}, expected {FORMAT!r}")
    if meta.get("version") != VERSION:
        raise _fail(
            where, f"'version' is {meta.get('version')!r}; this iil_jax reads version {VERSION}"
        )
    for key in ("num_episodes", "num_steps", "obs", "action_dim", "extras"):
        if key not in meta:
            raise _fail(where, f"missing key {key!r}")
    if meta["action_dim"] != ACTION_DIM:
        raise _fail(where, f"'action_dim' is {meta['action_dim']!r}, expected {ACTION_DIM}")
    if not isinstance(meta["obs"], dict) or not meta["obs"]:
        raise _fail(where, "'obs' must map at least one observation mode to its shape and dtype")
    for mode, spec in meta["obs"].items():
        if (
            not isinstance(spec, dict)
            or spec.get("dtype") not in OBS_DTYPES
            or not isinstance(spec.get("shape"), list)
        ):
            raise _fail(
                where,
                f"'obs.{mode}' must be {{'shape': [...], 'dtype': one of "
                f"{', '.join(OBS_DTYPES)}}}, got {spec!r}",
            )
    if obs_spec is not None:
        for mode, (shape, dtype) in obs_spec.items():
            want = {"shape": list(shape), "dtype": np.dtype(dtype).name}
            if meta["obs"].get(mode) != want:
                raise _fail(
                    where,
                    f"observation mode {mode!r} is {meta['obs'].get(mode)!r}; the env "
                    f"expects {want!r}",
                )
    return meta


def _read_arrays(path: Path, meta: dict[str, Any]) -> dict[str, np.ndarray]:
    """The arrays of ``steps.npz``, each checked against `meta`'s shapes and dtypes."""
    meta_file, steps_file = path / METADATA_FILE, path / STEPS_FILE
    try:
        with np.load(steps_file, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except Exception as e:  # zipfile / pickle / format errors all mean the same to a user
        raise _fail(str(steps_file), f"not a readable .npz archive ({e})") from e
    where = str(steps_file)
    n, e = meta["num_steps"], meta["num_episodes"]
    if not (isinstance(n, int) and isinstance(e, int) and n >= e >= 1):
        raise _fail(str(meta_file), f"need num_steps >= num_episodes >= 1, got {n}, {e}")
    required = ["action", "reward", "terminated", "truncated", "intervened"]
    required += ["episode_start", "episode_length"]
    required += [f"obs/{m}" for m in meta["obs"]] + [f"final_obs/{m}" for m in meta["obs"]]
    required += [f"extra/{x}" for x in meta["extras"]]
    for key in required:
        if key not in arrays:
            raise _fail(where, f"missing array {key!r}")
    known = set(required)
    unknown = sorted(k for k in arrays if k not in known)
    if unknown:
        raise _fail(where, f"unexpected arrays {unknown} (not listed in metadata.json)")

    for mode, spec in meta["obs"].items():
        _check(where, f"obs/{mode}", arrays[f"obs/{mode}"], (n, *spec["shape"]), spec["dtype"])
        _check(
            where,
            f"final_obs/{mode}",
            arrays[f"final_obs/{mode}"],
            (e, *spec["shape"]),
            spec["dtype"],
        )
        if spec["dtype"] == "float32":
            for key in (f"obs/{mode}", f"final_obs/{mode}"):
                if not np.all(np.isfinite(arrays[key])):
                    raise _fail(where, f"{key!r} contains NaN or inf")
    _check(where, "action", arrays["action"], (n, ACTION_DIM), "float32")
    _check(where, "reward", arrays["reward"], (n,), "float32")
    for key in ("terminated", "truncated", "intervened"):
        _check(where, key, arrays[key], (n,), "bool")
    for key in ("episode_start", "episode_length"):
        _check(where, key, arrays[key], (e,), "int64")
    for x in meta["extras"]:
        if arrays[f"extra/{x}"].shape[:1] != (n,):
            raise _fail(
                where, f"'extra/{x}' must have {n} rows, has shape {arrays[f'extra/{x}'].shape}"
            )
    return arrays


def _check_episodes(where: str, arrays: dict[str, np.ndarray]) -> None:
    """Values and episode boundaries: finite, actions in [-1, 1], episodes back to back, episode
    ends flagged on last steps only."""
    n = arrays["action"].shape[0]
    action = arrays["action"]
    if not np.all(np.isfinite(action)):
        raise _fail(where, "'action' contains NaN or inf")
    if np.abs(action).max(initial=0.0) > 1.0 + ACTION_TOLERANCE:
        raise _fail(where, f"'action' leaves [-1, 1] (max |a| = {np.abs(action).max():.4g})")
    if not np.all(np.isfinite(arrays["reward"])):
        raise _fail(where, "'reward' contains NaN or inf")
    lengths, starts = arrays["episode_length"], arrays["episode_start"]
    if np.any(lengths < 1):
        raise _fail(where, f"'episode_length' must be >= 1, got {lengths.min()}")
    if int(lengths.sum()) != n:
        raise _fail(where, f"'episode_length' sums to {int(lengths.sum())}, num_steps is {n}")
    expect = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    if not np.array_equal(starts, expect):
        bad = int(np.argmax(starts != expect))
        raise _fail(
            where,
            f"'episode_start' of episode {bad} is {starts[bad]}, expected "
            f"{expect[bad]} (episodes are stored back to back)",
        )
    term, trunc = arrays["terminated"], arrays["truncated"]
    last = np.zeros(n, bool)
    last[starts + lengths - 1] = True
    for key, flag in (("terminated", term), ("truncated", trunc)):
        if np.any(flag & ~last):
            step = int(np.argmax(flag & ~last))
            raise _fail(where, f"{key!r} is set at step {step}, which is not an episode's last")
    if np.any(term & trunc):
        raise _fail(
            where, f"'terminated' and 'truncated' both set at step {int(np.argmax(term & trunc))}"
        )


def load(
    path: str | Path, obs_spec: Mapping[str, tuple[tuple[int, ...], Any]] | None = None
) -> DemoSet:
    """Loads and validates a dataset directory. `obs_spec` (e.g. `env.observation_spec()`)
    additionally requires these observation modes with these shapes and dtypes.

    Raises DemoFormatError (a ValueError) naming the file and key of the first problem."""
    path = Path(path)
    meta = _read_metadata(path, obs_spec)
    arrays = _read_arrays(path, meta)
    _check_episodes(str(path / STEPS_FILE), arrays)
    action, term, trunc = arrays["action"], arrays["terminated"], arrays["truncated"]
    lengths, starts = arrays["episode_length"], arrays["episode_start"]
    return DemoSet(
        obs={m: arrays[f"obs/{m}"] for m in meta["obs"]},
        final_obs={m: arrays[f"final_obs/{m}"] for m in meta["obs"]},
        action=action,
        reward=arrays["reward"],
        terminated=term,
        truncated=trunc,
        intervened=arrays["intervened"],
        episode_start=starts,
        episode_length=lengths,
        extras={x: arrays[f"extra/{x}"] for x in meta["extras"]},
        metadata=meta,
    )


# ----------------------------------------------------------------------------- from rollouts


def episodes_from_rollout(
    records: Mapping[str, Any],
    keep: str = "success",
    extras: Sequence[str] = (),
    max_episodes: int | None = None,
) -> list[Episode]:
    """Cuts time-major lockstep records (every leaf (T, B, ...): observations, actions,
    rewards, terminated, truncated, done, success, next_observations; e.g. from
    `expert_rollout`) into the episodes that started and ended inside them, in order of their
    end (step, then world).

    keep: "success" (episodes that ended in success) or "all". `extras` names per-step record
    fields to carry along. Without an "intervened" record (an expert rollout, not a shared one)
    every step is a demonstration step: intervened=False. Host-side numpy."""
    if keep not in ("success", "all"):
        raise ValueError(f"keep must be 'success' or 'all', got {keep!r}")
    rec = dict(records)
    done = np.asarray(rec["done"], bool)
    n_env = done.shape[1]
    np_tree = lambda tree: {k: np.asarray(v) for k, v in tree.items()}
    obs, next_obs = np_tree(rec["observations"]), np_tree(rec["next_observations"])
    cols = {k: np.asarray(rec[k]) for k in ("actions", "rewards", "terminated", "truncated")}
    success = np.asarray(rec["success"], bool)
    extra = {k: np.asarray(rec[k]) for k in extras}
    intervened = np.asarray(rec["intervened"], bool) if "intervened" in rec else None
    out: list[tuple[int, int, Episode]] = []
    for b in range(n_env):
        start = 0
        for t in np.flatnonzero(done[:, b]):
            if keep == "all" or success[t, b]:
                s = slice(start, t + 1)
                steps = t + 1 - start
                out.append(
                    (
                        t,
                        b,
                        Episode(
                            obs={k: v[s, b] for k, v in obs.items()},
                            final_obs={k: v[t, b] for k, v in next_obs.items()},
                            action=cols["actions"][s, b].astype(np.float32),
                            reward=cols["rewards"][s, b].astype(np.float32),
                            terminated=cols["terminated"][s, b].astype(bool),
                            truncated=cols["truncated"][s, b].astype(bool),
                            intervened=(
                                np.zeros(steps, bool)
                                if intervened is None
                                else intervened[s, b].astype(bool)
                            ),
                            extras={k: v[s, b] for k, v in extra.items()},
                        ),
                    )
                )
            start = t + 1
    out.sort(key=lambda x: (x[0], x[1]))
    episodes = [ep for _, _, ep in out]
    return episodes[:max_episodes] if max_episodes is not None else episodes


def summary(demos: DemoSet) -> dict[str, Any]:
    """A few numbers that describe a dataset (host)."""
    lengths = demos.episode_length
    ends = demos.episode_start + lengths - 1
    return {
        "episodes": demos.num_episodes,
        "steps": demos.num_steps,
        "mean_length": float(lengths.mean()),
        "success_rate": float((demos.reward[ends] > 0).mean()),
        "obs_modes": sorted(demos.obs),
        "intervened_fraction": float(demos.intervened.mean()),
        "size_mb": math.fsum(a.nbytes for a in (*demos.obs.values(), demos.action)) / 1e6,
    }
