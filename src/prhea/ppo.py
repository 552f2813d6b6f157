"""PPO, the paper's model-free comparison (Table II's PPO2 column), run by prhea itself.

The paper took its PPO2 numbers from OpenAI Baselines' published results at 1M env steps.
prhea trains Stable-Baselines3's PPO (an optional extra: `pip install 'prhea[baselines]'`)
with RL Baselines3 Zoo's published MuJoCo hyperparameters (`ZOO`, its v4 entries, for the
v5 tasks) for 1M env steps, and plays it deterministically, as the Zoo's benchmark does, on
the same env seeds as the planners. SB3 over SBX, its JAX port: SBX depends on SB3 and
PyTorch as well, and on Zoo's Hopper settings it trained slower here (docs/benchmarks.md).

Weights are stored without pickle: `ppo.npz` holds the policy's tensors by name, the
observation normaliser's statistics (the Zoo normalises MuJoCo observations and rewards
with `VecNormalize`) and a JSON header with the hyperparameters, which rebuild the policy.
An interrupted PPO training starts again from zero (1M steps take about 20 minutes).
"""

from __future__ import annotations

import csv
import io
import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from prhea.files import atomic_write_bytes
from prhea.play import Episode, StepCallback, episode_limit
from prhea.sim import make_env

FILENAME = "ppo.npz"
FORMAT = "prhea-ppo"
PROGRESS_COLUMNS = ("sim_steps", "executed_steps", "wall_s", "score", "episode", "length")

# RL Baselines3 Zoo's hyperparams/ppo.yml, the entries for the v4 MuJoCo tasks (tuned, n_envs
# 1, normalize: true), and its "mujoco-defaults" (SB3's PPO defaults) for Ant and Swimmer.
_TUNED_POLICY = {"log_std_init": -2, "ortho_init": False, "activation": "relu", "net_arch": 256}
ZOO: dict[str, dict[str, Any]] = {
    "Ant-v5": {},
    "HalfCheetah-v5": {
        "batch_size": 64, "n_steps": 512, "gamma": 0.98, "learning_rate": 2.0633e-05,
        "ent_coef": 0.000401762, "clip_range": 0.1, "n_epochs": 20, "gae_lambda": 0.92,
        "max_grad_norm": 0.8, "vf_coef": 0.58096, "policy": _TUNED_POLICY,
    },
    "Hopper-v5": {
        "batch_size": 32, "n_steps": 512, "gamma": 0.999, "learning_rate": 9.80828e-05,
        "ent_coef": 0.00229519, "clip_range": 0.2, "n_epochs": 5, "gae_lambda": 0.99,
        "max_grad_norm": 0.7, "vf_coef": 0.835671, "policy": _TUNED_POLICY,
    },
    "Humanoid-v5": {
        "batch_size": 256, "n_steps": 512, "gamma": 0.95, "learning_rate": 3.56987e-05,
        "ent_coef": 0.00238306, "clip_range": 0.3, "n_epochs": 5, "gae_lambda": 0.9,
        "max_grad_norm": 2, "vf_coef": 0.431892, "policy": _TUNED_POLICY,
    },
    "InvertedDoublePendulum-v5": {
        "batch_size": 512, "n_steps": 128, "gamma": 0.98, "learning_rate": 0.000155454,
        "ent_coef": 1.05057e-06, "clip_range": 0.4, "n_epochs": 10, "gae_lambda": 0.8,
        "max_grad_norm": 0.5, "vf_coef": 0.695929,
    },
    "InvertedPendulum-v5": {
        "batch_size": 64, "n_steps": 32, "gamma": 0.999, "learning_rate": 0.000222425,
        "ent_coef": 1.37976e-07, "clip_range": 0.4, "n_epochs": 5, "gae_lambda": 0.9,
        "max_grad_norm": 0.3, "vf_coef": 0.19816,
    },
    "Swimmer-v5": {
        "gamma": 0.9999, "n_envs": 4, "n_steps": 1024, "batch_size": 256,
        "learning_rate": 6e-4, "gae_lambda": 0.98,
    },
    "Walker2d-v5": {
        "batch_size": 32, "n_steps": 512, "gamma": 0.99, "learning_rate": 5.05041e-05,
        "ent_coef": 0.000585045, "clip_range": 0.1, "n_epochs": 20, "gae_lambda": 0.95,
        "max_grad_norm": 1, "vf_coef": 0.871923,
    },
}  # fmt: skip


class BaselinesUnavailableError(ValueError):
    """Stable-Baselines3 is not installed."""


def _sb3():
    try:
        import stable_baselines3
        import torch
    except ImportError:
        raise BaselinesUnavailableError(
            "the ppo algorithm needs Stable-Baselines3: pip install 'prhea[baselines]'"
        ) from None
    return stable_baselines3, torch


def hyperparameters(env_id: str) -> dict[str, Any]:
    """The Zoo's settings for `env_id` (SB3's PPO defaults for a task it does not list)."""
    return json.loads(json.dumps(ZOO.get(env_id, {})))


def _build(env_id: str, venv, hp: dict[str, Any], seed: int):
    """SB3's PPO with `hp` (our JSON form of the Zoo's settings) on `venv`."""
    sb3, torch = _sb3()
    hp = dict(hp)
    hp.pop("n_envs", None)
    policy_kwargs = {}
    if "policy" in hp:
        policy = hp.pop("policy")
        width = int(policy["net_arch"])
        policy_kwargs = {
            "log_std_init": policy["log_std_init"],
            "ortho_init": policy["ortho_init"],
            "activation_fn": {"relu": torch.nn.ReLU, "tanh": torch.nn.Tanh}[policy["activation"]],
            "net_arch": {"pi": [width, width], "vf": [width, width]},
        }
    return sb3.PPO(
        "MlpPolicy", venv, seed=seed, device="cpu", verbose=0, policy_kwargs=policy_kwargs, **hp
    )


def train_ppo(
    env_id: str,
    seed: int,
    budget: int,
    run_dir: Path,
    threads: int = 1,
    progress: Callable[[int], None] | None = None,
    env_kwargs: dict[str, Any] | None = None,
) -> None:
    """Train PPO for `budget` env steps; writes `run_dir/config.json`, `progress.csv` (a
    row per finished training episode, as p-RHEA's) and the weights `ppo.npz`."""
    sb3, torch = _sb3()
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    torch.set_num_threads(max(1, threads))
    hp = hyperparameters(env_id)
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    env_kwargs = dict(env_kwargs or {})
    config = {
        "env_id": env_id,
        "seed": seed,
        "budget": budget,
        "hyperparameters": hp,
        "env_kwargs": env_kwargs,
    }
    atomic_write_bytes(run_dir / "config.json", json.dumps({"config": config}, indent=2).encode())
    # The Zoo normalises the rewards with the task's own discount
    venv = VecNormalize(
        DummyVecEnv([lambda: Monitor(make_env(env_id, **env_kwargs))] * int(hp.get("n_envs", 1))),
        gamma=float(hp.get("gamma", 0.99)),
    )
    venv.seed(seed)
    model = _build(env_id, venv, hp, seed)
    progress_csv = run_dir / "progress.csv"
    atomic_write_bytes(progress_csv, (",".join(PROGRESS_COLUMNS) + "\n").encode())
    started, episodes = time.perf_counter(), [0]

    class Progress(BaseCallback):
        def _on_step(self) -> bool:
            for info in self.locals["infos"]:
                if "episode" in info:
                    episodes[0] += 1
                    steps, wall = self.num_timesteps, round(time.perf_counter() - started, 3)
                    row = (steps, steps, wall, info["episode"]["r"], episodes[0])
                    with open(progress_csv, "a") as f:
                        f.write(",".join(map(str, (*row, info["episode"]["l"]))) + "\n")
            if progress is not None:
                progress(self.num_timesteps)
            return True

    try:
        model.learn(budget, callback=Progress())
        save_ppo(run_dir / FILENAME, env_id, model, venv, hp, seed, env_kwargs)
    finally:
        venv.close()


def save_ppo(
    path: Path,
    env_id: str,
    model,
    venv,
    hp: dict[str, Any],
    seed: int,
    env_kwargs: dict[str, Any] | None = None,
) -> None:
    """The policy's tensors and the observation statistics, npz + JSON, no pickle."""
    arrays = {f"policy/{k}": v.detach().cpu().numpy() for k, v in model.policy.state_dict().items()}
    arrays["obs_rms/mean"] = np.asarray(venv.obs_rms.mean, dtype=np.float64)
    arrays["obs_rms/var"] = np.asarray(venv.obs_rms.var, dtype=np.float64)
    header = {
        "format": FORMAT,
        "env_id": env_id,
        "seed": seed,
        "hyperparameters": hp,
        "clip_obs": float(venv.clip_obs),
        "epsilon": float(venv.epsilon),
        "timesteps": int(model.num_timesteps),
        "env_kwargs": dict(env_kwargs or {}),
    }
    buffer = io.BytesIO()
    np.savez(buffer, header=np.frombuffer(json.dumps(header).encode(), np.uint8), **arrays)
    atomic_write_bytes(path, buffer.getvalue())


class PPOAgent:
    """A trained PPO policy (a run directory or its `ppo.npz`) playing `env_id` (with the
    keyword arguments it was trained with, unless `env_kwargs` gives others)."""

    def __init__(
        self,
        env_id: str,
        path: Path,
        render: bool = False,
        env_kwargs: dict[str, Any] | None = None,
    ) -> None:
        from prhea.checkpoint import CheckpointError

        _, torch = _sb3()
        path = Path(path)
        path = path / FILENAME if path.is_dir() else path
        try:
            with np.load(path, allow_pickle=False) as f:
                header = json.loads(f["header"].tobytes())
                arrays = {k: f[k] for k in f.files if k != "header"}
        except (OSError, ValueError, KeyError) as exc:
            raise CheckpointError(f"no readable PPO weights at {path} ({exc})") from None
        if header.get("format") != FORMAT or header.get("env_id") != env_id:
            raise CheckpointError(f"{path} holds no PPO weights for {env_id}")
        self.env_id = env_id
        self.env_kwargs = dict(env_kwargs or header.get("env_kwargs", {}))
        render_mode = {"render_mode": "rgb_array"} if render else {}
        self.env = make_env(env_id, **self.env_kwargs, **render_mode)
        from stable_baselines3.common.vec_env import DummyVecEnv

        venv = DummyVecEnv([lambda: make_env(env_id, **self.env_kwargs)])
        model = _build(env_id, venv, header["hyperparameters"], int(header["seed"]))
        state = {
            k.removeprefix("policy/"): torch.from_numpy(v)
            for k, v in arrays.items()
            if k.startswith("policy/")
        }
        model.policy.load_state_dict(state)
        venv.close()
        self.policy = model.policy
        self.mean, self.var = arrays["obs_rms/mean"], arrays["obs_rms/var"]
        self.clip_obs, self.epsilon = header["clip_obs"], header["epsilon"]

    algo = "ppo"

    @property
    def episode_limit(self) -> int:
        return episode_limit(self.env)

    def act(self, obs: np.ndarray) -> np.ndarray:
        """The deterministic action for a raw observation (normalised as in training)."""
        normalized = np.clip(
            (obs - self.mean) / np.sqrt(self.var + self.epsilon), -self.clip_obs, self.clip_obs
        )
        action, _ = self.policy.predict(normalized.astype(np.float32), deterministic=True)
        return np.asarray(action, dtype=np.float64)

    def play(
        self,
        seed: int,
        max_steps: int | None = None,
        rng_seed: int | None = None,
        on_step: StepCallback | None = None,
        on_frame: Callable[[], None] | None = None,
    ) -> Episode:
        """One episode from `env.reset(seed=seed)` (`rng_seed` is unused: the policy acts
        deterministically). PPO plans nothing, so the episode's `sim_steps` is 0."""
        obs, _ = self.env.reset(seed=seed)
        if on_frame is not None:
            on_frame()
        actions, rewards, started = [], [], time.perf_counter()
        for step in range(max_steps or self.episode_limit):
            action = self.act(obs)
            obs, reward, terminated, truncated, _ = self.env.step(action)
            if on_frame is not None:
                on_frame()
            actions.append(action)
            rewards.append(float(reward))
            if on_step is not None:
                on_step(step + 1, float(np.sum(rewards)), 0, 0.0)
            if terminated or truncated:
                break
        return Episode(
            seed=seed,
            actions=np.array(actions, dtype=np.float64).reshape(len(actions), -1),
            rewards=np.array(rewards, dtype=np.float64),
            sim_steps=0,
            wall_s=time.perf_counter() - started,
        )

    def close(self) -> None:
        self.env.close()


def read_progress(path: Path) -> list[dict[str, float]]:
    """progress.csv rows as dicts (for tests and reports)."""
    with open(path) as f:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(f)]
