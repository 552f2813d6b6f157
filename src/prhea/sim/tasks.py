"""Per-task rewards, terminations and observations, mirroring Gymnasium's MuJoCo v5 `step()`.

Each task reads the few MjData quantities its v5 `step()` reads, recorded after every env step
by a forward model (`prhea.sim.mujoco`), and computes the same rewards, terminal flags and
observations, vectorised over any leading batch dimensions. The task parameters (reward
weights, healthy ranges, observation flags) are read from the Gymnasium env itself, so an env
made with non-default keyword arguments or a custom XML file stays exact.

A *record* is a dict of arrays with leading dimensions `(..., )`:
`time`, `qpos`, `qvel`, and the task's extra `fields` (names of `Field`s).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from gymnasium.envs.mujoco.ant_v5 import AntEnv
from gymnasium.envs.mujoco.half_cheetah_v5 import HalfCheetahEnv
from gymnasium.envs.mujoco.hopper_v5 import HopperEnv
from gymnasium.envs.mujoco.humanoid_v5 import HumanoidEnv
from gymnasium.envs.mujoco.inverted_double_pendulum_v5 import InvertedDoublePendulumEnv
from gymnasium.envs.mujoco.inverted_pendulum_v5 import InvertedPendulumEnv
from gymnasium.envs.mujoco.swimmer_v5 import SwimmerEnv
from gymnasium.envs.mujoco.walker2d_v5 import Walker2dEnv

Record = dict[str, np.ndarray]


@dataclass(frozen=True)
class Field:
    """An MjData quantity that a task reads after each env step: `getattr(data, attr)[index]`."""

    name: str
    attr: str
    index: Any = None

    def read(self, data: Any) -> Any:
        value = getattr(data, self.attr)
        return value if self.index is None else value[self.index]

    def write(self, data: Any, value: np.ndarray) -> None:
        getattr(data, self.attr)[... if self.index is None else self.index] = value


@dataclass(frozen=True)
class Range:
    """A healthy range: `low < rec[field][..., index] < high` (or <= if `closed`), for all.

    A task's ranges define both its healthy flag and its termination; the native kernel
    checks the same ranges after every step to stop a sequence at its first terminal step.
    """

    field: str
    index: Any
    low: float
    high: float
    closed: bool = False

    def holds(self, rec: Record) -> np.ndarray:
        value = rec[self.field][..., self.index]
        if self.closed:
            ok = (self.low <= value) & (value <= self.high)
        else:
            ok = (self.low < value) & (value < self.high)
        return ok if ok.ndim == rec["time"].ndim else np.all(ok, axis=-1)


def _finite(field: str) -> Range:
    return Range(field, slice(None), -np.inf, np.inf)


def _sum_squares(x: np.ndarray) -> np.ndarray:
    return np.sum(np.square(x), axis=-1)


class Task:
    """Reward, termination and observation of one Gymnasium MuJoCo v5 task.

    `fields` lists the MjData quantities beyond `qpos`, `qvel` and `time`; a task with none can
    be simulated from full physics states alone (`mujoco.rollout`). `needs_rne_post` says the
    task reads `cfrc_ext`, which Gymnasium computes with `mj_rnePostConstraint` after each step.
    """

    fields: tuple[Field, ...] = ()
    needs_rne_post = False
    ranges: tuple[Range, ...] = ()
    """Healthy while every range holds."""
    terminates = False
    """Whether leaving the healthy ranges ends the episode."""

    def __init__(self, env: Any) -> None:
        self.dt = float(env.dt)

    def position(self, rec: Record) -> np.ndarray:
        """The quantity whose change over a step gives the forward velocity, shape (..., k)."""
        return rec["qpos"][..., 0:1]

    def forward_velocity(self, rec: Record, before: np.ndarray) -> np.ndarray:
        return (self.position(rec)[..., 0] - before[..., 0]) / self.dt

    def reward(self, rec: Record, before: np.ndarray, actions: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def healthy(self, rec: Record) -> np.ndarray:
        healthy = np.ones(rec["time"].shape, dtype=bool)
        for healthy_range in self.ranges:
            healthy &= healthy_range.holds(rec)
        return healthy

    def terminated(self, rec: Record) -> np.ndarray:
        return ~self.healthy(rec) & self.terminates

    def observation(self, rec: Record) -> np.ndarray:
        raise NotImplementedError


def _qpos_qvel_obs(rec: Record, skip: int, clip_velocity: bool) -> np.ndarray:
    position = rec["qpos"][..., skip:]
    velocity = rec["qvel"]
    if clip_velocity:
        velocity = np.clip(velocity, -10, 10)
    return np.concatenate((position, velocity), axis=-1)


class Hopper(Task):
    """Hopper-v5: forward velocity + healthy reward - control cost; ends when unhealthy."""

    def __init__(self, env: HopperEnv) -> None:
        super().__init__(env)
        self.forward_weight = env._forward_reward_weight
        self.ctrl_weight = env._ctrl_cost_weight
        self.healthy_reward = env._healthy_reward
        self.terminates = env._terminate_when_unhealthy
        self.skip = int(bool(env._exclude_current_positions_from_observation))
        # state_vector()[2:] is qpos[2:] followed by qvel
        low, high = env._healthy_state_range
        self.ranges = (
            Range("qpos", slice(2, None), low, high),
            Range("qvel", slice(None), low, high),
            Range("qpos", 1, *env._healthy_z_range),
            Range("qpos", 2, *env._healthy_angle_range),
        )

    def reward(self, rec: Record, before: np.ndarray, actions: np.ndarray) -> np.ndarray:
        rewards = self.forward_weight * self.forward_velocity(rec, before)
        rewards = rewards + self.healthy(rec) * self.healthy_reward
        return rewards - self.ctrl_weight * _sum_squares(actions)

    def observation(self, rec: Record) -> np.ndarray:
        return _qpos_qvel_obs(rec, self.skip, clip_velocity=True)


class Walker2d(Hopper):
    """Walker2d-v5: as Hopper, with healthy ranges on height and angle only."""

    def __init__(self, env: Walker2dEnv) -> None:
        Task.__init__(self, env)
        self.forward_weight = env._forward_reward_weight
        self.ctrl_weight = env._ctrl_cost_weight
        self.healthy_reward = env._healthy_reward
        self.terminates = env._terminate_when_unhealthy
        self.skip = int(bool(env._exclude_current_positions_from_observation))
        self.ranges = (
            Range("qpos", 1, *env._healthy_z_range),
            Range("qpos", 2, *env._healthy_angle_range),
        )


class HalfCheetah(Task):
    """HalfCheetah-v5: forward velocity - control cost; never terminates."""

    def __init__(self, env: HalfCheetahEnv) -> None:
        super().__init__(env)
        self.forward_weight = env._forward_reward_weight
        self.ctrl_weight = env._ctrl_cost_weight
        self.skip = int(bool(env._exclude_current_positions_from_observation))

    def reward(self, rec: Record, before: np.ndarray, actions: np.ndarray) -> np.ndarray:
        forward = self.forward_weight * self.forward_velocity(rec, before)
        return forward - self.ctrl_weight * _sum_squares(actions)

    def observation(self, rec: Record) -> np.ndarray:
        return _qpos_qvel_obs(rec, self.skip, clip_velocity=False)


class Swimmer(HalfCheetah):
    """Swimmer-v5: as HalfCheetah; velocity from the (x, y) root position."""

    def __init__(self, env: SwimmerEnv) -> None:
        super().__init__(env)
        self.skip = 2 * int(bool(env._exclude_current_positions_from_observation))

    def position(self, rec: Record) -> np.ndarray:
        return rec["qpos"][..., 0:2]


class InvertedPendulum(Task):
    """InvertedPendulum-v5: reward 1 while the pole stays within 0.2 rad."""

    terminates = True
    ranges = (_finite("qpos"), _finite("qvel"), Range("qpos", 1, -0.2, 0.2, closed=True))

    def observation(self, rec: Record) -> np.ndarray:
        return np.concatenate((rec["qpos"], rec["qvel"]), axis=-1)

    def reward(self, rec: Record, before: np.ndarray, actions: np.ndarray) -> np.ndarray:
        return self.healthy(rec).astype(np.float64)


class InvertedDoublePendulum(Task):
    """InvertedDoublePendulum-v5: alive bonus - distance and velocity penalties of the tip."""

    fields = (
        Field("tip", "site_xpos", 0),
        Field("cart_constraint", "qfrc_constraint", slice(0, 1)),
    )
    terminates = True
    # v5 ends the episode when the tip's height y <= 1 (a NaN y counts as terminal here)
    ranges = (Range("tip", 2, 1.0, np.inf),)

    def __init__(self, env: InvertedDoublePendulumEnv) -> None:
        super().__init__(env)
        self.healthy_reward = env._healthy_reward

    def reward(self, rec: Record, before: np.ndarray, actions: np.ndarray) -> np.ndarray:
        x, y = rec["tip"][..., 0], rec["tip"][..., 2]
        v1, v2 = rec["qvel"][..., 1], rec["qvel"][..., 2]
        dist_penalty = 0.01 * x**2 + (y - 2) ** 2
        vel_penalty = 1e-3 * v1**2 + 5e-3 * v2**2
        alive_bonus = self.healthy_reward * self.healthy(rec)
        return alive_bonus - dist_penalty - vel_penalty

    def observation(self, rec: Record) -> np.ndarray:
        qpos = rec["qpos"]
        return np.concatenate(
            (
                qpos[..., :1],
                np.sin(qpos[..., 1:]),
                np.cos(qpos[..., 1:]),
                np.clip(rec["qvel"], -10, 10),
                np.clip(rec["cart_constraint"], -10, 10),
            ),
            axis=-1,
        )


class Ant(Task):
    """Ant-v5: forward velocity of the main body + healthy - control and contact costs."""

    needs_rne_post = True

    def __init__(self, env: AntEnv) -> None:
        super().__init__(env)
        self.forward_weight = env._forward_reward_weight
        self.ctrl_weight = env._ctrl_cost_weight
        self.contact_weight = env._contact_cost_weight
        self.healthy_reward = env._healthy_reward
        self.terminates = env._terminate_when_unhealthy
        self.ranges = (
            _finite("qpos"),
            _finite("qvel"),
            Range("qpos", 2, *env._healthy_z_range, closed=True),
        )
        self.force_range = env._contact_force_range
        self.skip = 2 * int(bool(env._exclude_current_positions_from_observation))
        self.include_cfrc_ext = env._include_cfrc_ext_in_observation
        main_body = env.data.body(env._main_body).id
        self.fields = (
            Field("main_xy", "xpos", (main_body, slice(0, 2))),
            Field("cfrc_ext", "cfrc_ext"),
        )

    def position(self, rec: Record) -> np.ndarray:
        return rec["main_xy"]

    def contact_forces(self, rec: Record) -> np.ndarray:
        return np.clip(rec["cfrc_ext"], *self.force_range)

    def reward(self, rec: Record, before: np.ndarray, actions: np.ndarray) -> np.ndarray:
        rewards = self.forward_velocity(rec, before) * self.forward_weight
        rewards = rewards + self.healthy(rec) * self.healthy_reward
        forces = self.contact_forces(rec)
        contact_cost = self.contact_weight * np.sum(np.square(forces), axis=(-2, -1))
        return rewards - (self.ctrl_weight * _sum_squares(actions) + contact_cost)

    def observation(self, rec: Record) -> np.ndarray:
        parts = [rec["qpos"][..., self.skip :], rec["qvel"]]
        if self.include_cfrc_ext:
            forces = self.contact_forces(rec)[..., 1:, :]
            parts.append(forces.reshape(*forces.shape[:-2], -1))
        return np.concatenate(parts, axis=-1)


class Humanoid(Task):
    """Humanoid-v5: forward velocity of the centre of mass + healthy - control, contact costs."""

    needs_rne_post = True
    fields = (
        Field("xipos", "xipos"),
        Field("cinert", "cinert"),
        Field("cvel", "cvel"),
        Field("qfrc_actuator", "qfrc_actuator"),
        Field("cfrc_ext", "cfrc_ext"),
    )

    def __init__(self, env: HumanoidEnv) -> None:
        super().__init__(env)
        self.forward_weight = env._forward_reward_weight
        self.ctrl_weight = env._ctrl_cost_weight
        self.contact_weight = env._contact_cost_weight
        self.contact_cost_range = env._contact_cost_range
        self.healthy_reward = env._healthy_reward
        self.terminates = env._terminate_when_unhealthy
        self.ranges = (Range("qpos", 2, *env._healthy_z_range),)
        self.skip = 2 * int(bool(env._exclude_current_positions_from_observation))
        self.body_mass = np.array(env.model.body_mass)
        # Gymnasium tests these flags with `is True`
        self.include = (
            ("cinert", env._include_cinert_in_observation is True),
            ("cvel", env._include_cvel_in_observation is True),
            ("qfrc_actuator", env._include_qfrc_actuator_in_observation is True),
            ("cfrc_ext", env._include_cfrc_ext_in_observation is True),
        )

    def position(self, rec: Record) -> np.ndarray:
        num = np.einsum("b,...bj->...j", self.body_mass, rec["xipos"])
        return (num / self.body_mass.sum())[..., 0:2]

    def reward(self, rec: Record, before: np.ndarray, actions: np.ndarray) -> np.ndarray:
        rewards = self.forward_weight * self.forward_velocity(rec, before)
        rewards = rewards + self.healthy(rec) * self.healthy_reward
        contact_cost = self.contact_weight * np.sum(np.square(rec["cfrc_ext"]), axis=(-2, -1))
        contact_cost = np.clip(contact_cost, *self.contact_cost_range)
        return rewards - (self.ctrl_weight * _sum_squares(actions) + contact_cost)

    def observation(self, rec: Record) -> np.ndarray:
        parts = [rec["qpos"][..., self.skip :], rec["qvel"]]
        for name, included in self.include:
            if not included:
                continue
            value = rec[name]
            if name == "qfrc_actuator":
                parts.append(value[..., 6:])
            else:
                value = value[..., 1:, :]
                parts.append(value.reshape(*value.shape[:-2], -1))
        return np.concatenate(parts, axis=-1)


# The exact Gymnasium classes served natively; subclasses may override `step`, so they take
# the generic path instead.
NATIVE_TASKS: dict[type, type[Task]] = {
    AntEnv: Ant,
    HalfCheetahEnv: HalfCheetah,
    HopperEnv: Hopper,
    HumanoidEnv: Humanoid,
    InvertedPendulumEnv: InvertedPendulum,
    InvertedDoublePendulumEnv: InvertedDoublePendulum,
    SwimmerEnv: Swimmer,
    Walker2dEnv: Walker2d,
}

PAPER_TASKS = (
    "Ant-v5",
    "HalfCheetah-v5",
    "Hopper-v5",
    "Humanoid-v5",
    "InvertedPendulum-v5",
    "InvertedDoublePendulum-v5",
    "Swimmer-v5",
    "Walker2d-v5",
)


def native_task(env: Any) -> Task | None:
    """The native task for an unwrapped Gymnasium env, or None if it has none."""
    cls = NATIVE_TASKS.get(type(env))
    return cls(env) if cls is not None else None
