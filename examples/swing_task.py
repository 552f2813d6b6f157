"""A task of one's own for prhea: swing a pendulum up. A MuJoCo model (swing.xml) and a
Gymnasium MujocoEnv, registered as Swing-v0 when this module is imported.

    PYTHONPATH=examples prhea play swing_task:Swing-v0 --max-steps 100
    PYTHONPATH=examples prhea train swing_task:Swing-v0 --budget 300000

prhea plans on any MujocoEnv whose reward, termination and observation follow from the
MuJoCo state (qpos, qvel, ...) and the action, and whose class has `_get_obs()`: keep what
the reward reads in MjData (a goal in qpos or a mocap body, not in a Python attribute), or
the planner's copies cannot predict it and prhea stops at the first step that differs.
"""

from pathlib import Path

import gymnasium as gym
import numpy as np
from gymnasium.envs.mujoco.mujoco_env import MujocoEnv

XML = Path(__file__).with_name("swing.xml")


class Swing(MujocoEnv):
    """Reward: the pole tip's height (-1 hanging, 1 upright) less a control cost."""

    metadata = {"render_modes": ["human", "rgb_array", "depth_array", "rgbd_tuple"]}

    def __init__(self, control_cost: float = 0.01, frame_skip: int = 2, **kwargs) -> None:
        self.control_cost = control_cost
        observation_space = gym.spaces.Box(-np.inf, np.inf, (3,), np.float64)
        self.metadata = {**self.metadata, "render_fps": round(1 / (0.01 * frame_skip))}
        super().__init__(str(XML), frame_skip, observation_space=observation_space, **kwargs)

    def _get_obs(self) -> np.ndarray:
        angle, velocity = self.data.qpos[0], self.data.qvel[0]
        return np.array([np.cos(angle), np.sin(angle), velocity])

    def step(self, action: np.ndarray):
        self.do_simulation(action, self.frame_skip)
        height = -np.cos(self.data.qpos[0])
        reward = height - self.control_cost * float(np.sum(np.square(action)))
        return self._get_obs(), reward, False, False, {"height": height}

    def reset_model(self) -> np.ndarray:
        noise = self.np_random.uniform(-0.1, 0.1, 2)
        self.set_state(self.init_qpos + noise[:1], self.init_qvel + noise[1:])
        return self._get_obs()


gym.register("Swing-v0", entry_point=Swing, max_episode_steps=200)
