"""The forward model for an env: the fastest exact backend that serves it."""

from __future__ import annotations

import gymnasium as gym
from gymnasium.envs.mujoco.mujoco_env import MujocoEnv

from prhea import kernel as native_library
from prhea.sim import native
from prhea.sim.envcopy import EnvCopyModel
from prhea.sim.mujoco import PAPER_TASKS, SUPPORTED, ForwardModel, UnsupportedEnvError
from prhea.sim.native import NativeModel
from prhea.sim.tasks import native_task
from prhea.sim.threaded import ThreadedModel

BACKENDS = ("auto", "native", "threads", "env-copy")


def make_forward_model(
    env: gym.Env, threads: int | None = None, backend: str = "auto"
) -> ForwardModel:
    """The forward model for `env`: by default the fastest exact one.

    `backend` forces one: "native" (the C kernel, for the 8 paper tasks), "threads" (Python
    threads calling mj_step, the fallback where the kernel is not built) or "env-copy" (any
    MujocoEnv, through the env's own step).
    """
    unwrapped = getattr(env, "unwrapped", env)
    if not isinstance(unwrapped, MujocoEnv):
        raise UnsupportedEnvError(f"{type(unwrapped).__name__} has no MuJoCo state; {SUPPORTED}")
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; choose from {', '.join(BACKENDS)}")
    try:
        task = native_task(unwrapped)
    except (TypeError, ValueError) as exc:  # e.g. an env keyword of the wrong shape
        name = unwrapped.spec.id if unwrapped.spec else type(unwrapped).__name__
        raise UnsupportedEnvError(
            f"{name}'s settings do not fit its task ({type(exc).__name__}: {exc})"
        ) from None
    if backend == "env-copy" or task is None:
        if backend not in ("auto", "env-copy"):
            name = unwrapped.spec.id if unwrapped.spec else type(unwrapped).__name__
            raise UnsupportedEnvError(
                f"backend {backend!r} runs the paper's eight tasks only "
                f"({', '.join(PAPER_TASKS)}); {name} plans with --backend env-copy (or auto), "
                "through its own step"
            )
        return EnvCopyModel(env, threads)
    kernel = native.load() if backend in ("auto", "native") else None
    if kernel is not None:
        try:
            return NativeModel(env, task, kernel, threads)
        except IndexError as exc:  # an xml_file whose model lacks what the task reads
            name = unwrapped.spec.id if unwrapped.spec else type(unwrapped).__name__
            raise UnsupportedEnvError(
                f"{name}'s model does not have the joints or bodies its task reads "
                f"({exc}); is its xml_file a model of {name}? --backend env-copy plans "
                "through the env's own step"
            ) from None
    if backend == "native":
        why = (
            f"is disabled by {native_library.DISABLE_VARIABLE}"
            if native_library.disabled()
            else "is not built (reinstall prhea with a C compiler)"
        )
        raise UnsupportedEnvError(f"the native kernel {why}")
    return ThreadedModel(env, task, threads)
