"""What prhea needs of an env it is given (`make_env`): Box spaces, keyword arguments it
resets with, and model files made absolute where they exist here and fingerprinted, so
that a run or a grid job notices its model file edited in place."""

from __future__ import annotations

import hashlib
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

# Keyword arguments of Gymnasium's MuJoCo envs that name a file the physics comes from
FILE_KWARGS = ("xml_file",)


def resolve_env_kwargs(kwargs: dict[str, Any]) -> dict[str, Any]:
    """`kwargs` with a relative model file made absolute, relative to where the command
    runs, unless it names one of Gymnasium's own assets and no file here: Gymnasium looks
    for every relative path among its assets, so that a missing file would be reported
    there and not here."""
    resolved = dict(kwargs or {})
    for key in FILE_KWARGS:
        value = resolved.get(key)
        relative = isinstance(value, str) and not os.path.isabs(value)
        if relative and (os.path.isfile(value) or not (_GYMNASIUM_ASSETS / value).is_file()):
            resolved[key] = os.path.abspath(value)
    return resolved


# Where Gymnasium's MuJoCo envs look for a relative xml_file
_GYMNASIUM_ASSETS = Path(gym.__file__).parent / "envs" / "mujoco" / "assets"


def env_files(kwargs: dict[str, Any]) -> dict[str, str]:
    """The SHA-256 of each model file that `kwargs` name ("missing" if it is not there), so
    that a run or a grid job notices the file edited in place under the same name."""
    files = {}
    for key, value in resolve_env_kwargs(kwargs).items():
        if key in FILE_KWARGS and isinstance(value, str):
            try:
                files[key] = hashlib.sha256(Path(value).read_bytes()).hexdigest()
            except OSError:
                files[key] = "missing"
    return files


# Set while `make_env` compiles one of Gymnasium's own models (no xml_file given): a
# deprecation in Gymnasium's XML (half_cheetah.xml's settotalmass) is not the user's to act on.
_compiling_gymnasium_asset = False


@contextmanager
def compiling(env_id: str, kwargs: dict[str, Any]) -> Iterator[None]:
    """While active, `env_id` (made with `kwargs`) is being made: `asset_deprecation` then
    knows whether its model file is one of Gymnasium's own."""
    global _compiling_gymnasium_asset
    spec = gym.spec(env_id) if env_id in gym.registry else None
    entry = spec.entry_point if spec is not None and isinstance(spec.entry_point, str) else ""
    _compiling_gymnasium_asset = entry.startswith("gymnasium.envs.mujoco") and (
        "xml_file" not in kwargs
    )
    try:
        yield
    finally:
        _compiling_gymnasium_asset = False


def asset_deprecation(message: str) -> bool:
    """Whether `message` is a MuJoCo deprecation warning about one of Gymnasium's own model
    files, compiled by `make_env`: MuJoCo's warning handlers of prhea drop it."""
    return _compiling_gymnasium_asset and "deprecated" in message


def unplannable(env: gym.Env, env_id: str, kwargs: dict[str, Any]) -> str | None:
    """Why prhea cannot plan on `env`, made from `env_id` with `kwargs`; None if it can."""
    for kind, space in (("action", env.action_space), ("observation", env.observation_space)):
        if not isinstance(space, gym.spaces.Box):
            return (
                f"{env_id!r} has a {type(space).__name__} {kind} space; prhea plans "
                "continuous actions and learns from flat observations (Box spaces)"
            )
    frame_skip = getattr(env.unwrapped, "frame_skip", 1)
    if not isinstance(frame_skip, int | np.integer) or frame_skip < 1:
        # MuJoCo runs no physics for nstep < 1: every step would return the start state
        return f"{env_id}'s frame_skip is {frame_skip!r}; it must be a whole number >= 1"
    if kwargs:  # values that gymnasium.make takes but the first reset chokes on
        try:
            env.reset(seed=0)
        except Exception as exc:
            given = ", ".join(f"{k}={v!r}" for k, v in kwargs.items())
            message = " ".join(f"{type(exc).__name__}: {exc}".split())
            return f"cannot reset {env_id} with {given} ({message})"
    return None
