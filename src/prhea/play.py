"""Real play: episodes in the Gymnasium env, the ground truth (T = 1).

Each step reads the env's state into the planner's simulator copy, plans one cycle, and steps
the env with the first action of the best sequence. The env's reward is checked against the
forward model's prediction for that action: they must agree, or the forward model is wrong.
"""

from __future__ import annotations

import io
import json
import os
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import gymnasium as gym
import numpy as np

from prhea import clock
from prhea.files import atomic_write_bytes, default_mode
from prhea.planner import Planner

if TYPE_CHECKING:
    import mujoco


class ForwardModelMismatchError(RuntimeError):
    """The env's reward differs from the planner's prediction for the same action."""


REWARD_TOLERANCE = 1e-9  # relative, and absolute below 1: the models are exact to round-off


def check_reward(
    reward: float, predicted: float, where: str, tolerance: float = REWARD_TOLERANCE
) -> None:
    """Raise `ForwardModelMismatchError` unless the real env's `reward` equals the planner's
    `predicted` one for the same action (a NaN on either side never does); `where` names the
    step in the message. Real play and training check every executed step with it."""
    if not abs(reward - predicted) <= tolerance * max(1.0, abs(reward)):
        raise ForwardModelMismatchError(
            f"{where}: env reward {float(reward)!r} != predicted {float(predicted)!r}; the "
            "forward model does not match this env (a reward that depends on the env's "
            "Python state, such as a goal drawn in reset() or a step counter, or on "
            "randomness in step(), cannot be predicted from the MuJoCo state: keep it in "
            "MjData, e.g. in qpos or a mocap body)"
        )


@dataclass(frozen=True)
class Episode:
    seed: int
    actions: np.ndarray
    rewards: np.ndarray
    sim_steps: int
    wall_s: float

    @property
    def score(self) -> float:
        return float(self.rewards.sum())

    @property
    def length(self) -> int:
        return len(self.rewards)

    def summary(self) -> dict:
        return {
            "seed": self.seed,
            "return": self.score,
            "length": self.length,
            "sim_steps": self.sim_steps,
            "wall_s": round(self.wall_s, 3),
        }


StepCallback = Callable[[int, float, int, float], None]


def episode_limit(env: gym.Env | None, spec=None) -> int:
    """The steps an episode of `env` (or of an env with `spec`) may last: its TimeLimit,
    else the paper's 1000."""
    spec = spec if env is None else env.spec
    return spec.max_episode_steps if spec and spec.max_episode_steps else 1000


@dataclass(frozen=True)
class PartialEpisode:
    """An episode stopped part way: what it played, and what the planner's next cycle
    starts from (`Planner.state_arrays()`: the warm start and the optimiser's carry)."""

    seed: int
    actions: np.ndarray
    rewards: np.ndarray
    sim_steps: int
    wall_s: float
    planner_state: dict[str, np.ndarray]


class ReplayMismatchError(RuntimeError):
    """A saved part of an episode does not replay to the rewards it recorded."""


def replay_prefix(
    env: gym.Env, start: PartialEpisode, on_frame: Callable[[], None] | None = None
) -> None:
    """Step `env` (just reset with the episode's seed) through `start`'s actions; each
    reward must equal the recorded one bit for bit, since the env is deterministic."""
    for step, (action, recorded) in enumerate(zip(start.actions, start.rewards, strict=True)):
        _, reward, terminated, truncated, _ = env.step(action)
        if on_frame is not None:
            on_frame()
        if float(reward) != float(recorded) or (
            (terminated or truncated) and step < len(start.actions) - 1
        ):
            raise ReplayMismatchError(
                f"the saved episode (seed {start.seed}) does not replay: step {step} gave "
                f"reward {reward!r}, saved {recorded!r}; delete the partial episode to replay it"
            )


def play_episode(
    env: gym.Env,
    planner: Planner,
    seed: int,
    max_steps: int,
    on_step: StepCallback | None = None,
    tolerance: float = REWARD_TOLERANCE,
    on_frame: Callable[[], None] | None = None,
    start: PartialEpisode | None = None,
    on_partial: Callable[[PartialEpisode], None] | None = None,
) -> Episode:
    """Play one episode from `env.reset(seed=seed)`, planning every step.

    `on_step(step, running_return, sim_steps, sim_steps_per_s)` is called after each step;
    `on_frame()` after the reset and after each step (to record a video; its time is not
    counted in the episode's `wall_s`). `start` continues
    an episode saved part way (its actions are replayed in the env, which must give the
    same rewards, then the planner's warm start and carry are restored; the caller restores
    the planner's generator); `on_partial(partial)` is called after each step with the
    episode so far, for the caller to save when it sees fit.
    """
    env.reset(seed=seed)
    planner.reset()
    if on_frame is not None:
        on_frame()
    data = env.unwrapped.data
    actions, rewards = [], []
    sim_steps, wall_before = 0, 0.0
    if start is not None:
        replay_prefix(env, start, on_frame)
        actions, rewards = list(start.actions), [float(r) for r in start.rewards]
        sim_steps, wall_before = start.sim_steps, start.wall_s
        planner.load_state_arrays(start.planner_state)
    started = clock.running() - wall_before  # moved on by the frames' rendering time
    for step in range(len(actions), max_steps):
        plan = planner.plan(planner.model.capture(data))
        action = plan.actions[0]
        _, reward, terminated, truncated, _ = env.step(action)
        check_reward(reward, plan.rewards[0], f"step {step}", tolerance)
        planner.advance(1)
        if on_frame is not None:  # a video's frames are not the episode's wall time
            rendering = clock.running()
            on_frame()
            started += clock.running() - rendering
        actions.append(action)
        rewards.append(float(reward))
        sim_steps += plan.sim_steps
        if on_step is not None:
            elapsed = clock.running() - started
            on_step(step + 1, float(np.sum(rewards)), sim_steps, sim_steps / max(elapsed, 1e-9))
        if terminated or truncated:
            break
        if on_partial is not None:
            elapsed = clock.running() - started
            on_partial(
                PartialEpisode(
                    seed,
                    np.array(actions),
                    np.array(rewards),
                    sim_steps,
                    elapsed,
                    planner.state_arrays(),
                )  # fmt: skip
            )
    return Episode(
        seed=seed,
        actions=np.array(actions, dtype=np.float64).reshape(-1, planner.model.action_dim),
        rewards=np.array(rewards, dtype=np.float64),
        sim_steps=sim_steps,
        wall_s=clock.running() - started,
    )


def save_trajectory(
    path: Path,
    env_id: str,
    episode: Episode,
    env_kwargs: dict | None = None,
    planner: dict | None = None,
) -> None:
    """One `.npz` per episode: env_id, seed, actions (T, act_dim), rewards (T), and as JSON
    the env's keyword arguments (`env_kwargs`, where there are any) and the settings of the
    planner that played it (`planner`, where given)."""
    buffer = io.BytesIO()
    extra = {"env_kwargs": np.array(json.dumps(env_kwargs))} if env_kwargs else {}
    if planner:
        extra["planner"] = np.array(json.dumps(planner))
    np.savez(
        buffer,
        env_id=np.array(env_id),
        seed=np.array(episode.seed, dtype=np.int64),
        actions=episode.actions,
        rewards=episode.rewards,
        **extra,
    )
    atomic_write_bytes(path, buffer.getvalue())


def replay_return(path: Path) -> tuple[float, float]:
    """Replay a saved trajectory in a fresh `gymnasium.make(env_id, **env_kwargs)` (the
    keyword arguments it was played with): (replayed, saved) return."""
    with np.load(path, allow_pickle=False) as f:
        env_id, seed = str(f["env_id"]), int(f["seed"])
        actions, rewards = f["actions"], f["rewards"]
        env_kwargs = json.loads(str(f["env_kwargs"])) if "env_kwargs" in f.files else {}
    env = gym.make(env_id, **env_kwargs)
    env.reset(seed=seed)
    replayed = []
    for action in actions:
        _, reward, terminated, truncated, _ = env.step(action)
        replayed.append(float(reward))
        if terminated:
            break
    env.close()
    # summed as the saved rewards are, so that an exact replay gives the same number
    return float(np.sum(np.array(replayed, dtype=rewards.dtype))), float(rewards.sum())


class NoRenderingError(RuntimeError):
    """No OpenGL backend for offscreen rendering."""


# MuJoCo's offscreen OpenGL backends on Linux, and what each needs
GL_BACKENDS = {"egl": "a GPU driver or Mesa's libEGL", "osmesa": "Mesa's libOSMesa"}


def _other_backends() -> str:
    """What to try where the MUJOCO_GL backend in use failed."""
    current = os.environ.get("MUJOCO_GL", "").lower()
    others = [f"MUJOCO_GL={name} ({needs})" for name, needs in GL_BACKENDS.items()]
    others = [o for o in others if not o.startswith(f"MUJOCO_GL={current} ")]
    return "try " + " or ".join(others) if others else "install a GL backend"


def _free_quietly(error: BaseException) -> None:
    """Free what a failed render left half made (a viewer, a GL context) now, without the
    errors their destructors print about the attributes they never got."""
    import gc
    import sys
    import traceback

    previous = sys.unraisablehook

    def hook(unraisable: object) -> None:
        if isinstance(getattr(unraisable, "exc_value", None), KeyboardInterrupt):
            previous(unraisable)  # a Ctrl-C still counts (prhea.cli's hook)

    sys.unraisablehook = hook
    try:
        traceback.clear_frames(error.__traceback__)
        error.__traceback__ = None
        gc.collect()
    finally:
        sys.unraisablehook = previous


def tracking_camera(model: mujoco.MjModel) -> int:
    """The id of the model's first camera that follows the robot (MuJoCo's `track` or
    `trackcom` mode; Gymnasium's locomotion tasks name theirs "track"), or -1 for none."""
    import mujoco

    modes = mujoco.mjtCamLight
    following = {int(modes.mjCAMLIGHT_TRACK), int(modes.mjCAMLIGHT_TRACKCOM)}
    for cam in range(model.ncam):
        if int(model.cam_mode[cam]) in following:
            return cam
    return -1


def moving_root(model: mujoco.MjModel) -> int:
    """The root body of a robot that moves about (a body with a free or a sliding joint: a
    walker, a planar walker's rootx, a cart on its rail), or -1 for none (a fixed base,
    whose hinges a still camera shows best)."""
    import mujoco

    moving = {int(mujoco.mjtJoint.mjJNT_FREE), int(mujoco.mjtJoint.mjJNT_SLIDE)}
    for joint in range(model.njnt):
        if int(model.jnt_type[joint]) in moving:
            return int(model.body_rootid[int(model.jnt_bodyid[joint])])
    return -1


class VideoRecorder:
    """Frames of `env.render()` into an MP4 file, written atomically when closed.

    Where the model has a camera that follows the robot, the frames come from it:
    Gymnasium's default free camera stays where the episode started, and a Hopper leaves its
    view within a few seconds. A model without one whose robot moves about (InvertedPendulum's
    cart) is filmed by the free camera tracking the robot's root body (`mjCAMERA_TRACKING`)."""

    def __init__(self, env: gym.Env, path: Path) -> None:
        import imageio.v2 as imageio

        renderer = getattr(env.unwrapped, "mujoco_renderer", None)
        self.renderer, self.follow = renderer, -1
        # camera_id -1 is the free camera, Gymnasium's choice where none was asked for
        if renderer is not None and renderer.camera_id == -1:
            model = env.unwrapped.model
            renderer.camera_id = tracking_camera(model)
            if renderer.camera_id == -1 and (root := moving_root(model)) >= 0:
                # None: Gymnasium's viewer then leaves the camera's type as set here
                renderer.camera_id, self.follow = None, root
        self.env, self.path = env, Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(
            dir=self.path.parent, prefix=f".{self.path.name}.", suffix=".mp4"
        )
        os.close(fd)
        self.tmp = Path(tmp)
        fps = env.metadata.get("render_fps", 30)
        self.writer = imageio.get_writer(self.tmp, fps=fps, codec="libx264", macro_block_size=8)

    def __call__(self) -> None:
        import warnings

        # a backend's warnings (GLFW's "DISPLAY is missing") explain its failure: they go
        # into the one error line, and are shown as usual when the frame renders
        with warnings.catch_warnings(record=True) as warned:
            warnings.simplefilter("always")
            try:
                frame = self._render()
            except Exception as exc:  # the GL backends raise many kinds of errors
                said = [str(w.message) for w in warned[:1]]
                reason = "; ".join([f"{type(exc).__name__}: {exc}", *said])
                _free_quietly(exc)
                raise NoRenderingError(
                    f"offscreen rendering failed ({reason}); {_other_backends()}"
                ) from None
        for w in warned:
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
        self.writer.append_data(frame)

    def _render(self) -> np.ndarray:
        if self.follow >= 0 and getattr(self.renderer, "viewer", None) is None:
            self.env.render()  # makes the viewer, whose camera is then set to follow
        if self.follow >= 0:
            import mujoco

            camera = self.renderer.viewer.cam
            camera.type, camera.trackbodyid = mujoco.mjtCamera.mjCAMERA_TRACKING, self.follow
        return self.env.render()

    def close(self, keep: bool = True) -> None:
        self.writer.close()
        if keep:
            default_mode(self.tmp)
            os.replace(self.tmp, self.path)
        else:
            self.tmp.unlink(missing_ok=True)
