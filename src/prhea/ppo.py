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
A training checkpoints its whole state every minute and when it is asked to stop
(`ppo-checkpoint.npz`, no pickle either), and goes on from there to the same weights as a
run never stopped: 1M steps took 1-2 hours on this project's loaded 2-core machine.
"""

from __future__ import annotations

import csv
import io
import json
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from prhea import checkpoint, clock
from prhea.files import atomic_write_bytes, keep_rows
from prhea.play import Episode, StepCallback, episode_limit
from prhea.sim import make_env
from prhea.sim.envcopy import fixed_size_fields
from prhea.stopping import handling

FILENAME = "ppo.npz"
CHECKPOINT = "ppo-checkpoint.npz"
CHECKPOINT_EVERY_S = 60.0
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
    with warnings.catch_warnings():
        # the Zoo's InvertedPendulum settings (batch 64 of a 32-step rollout) are its own
        # choice; SB3 warns of them at every construction, across the progress bar
        warnings.filterwarnings("ignore", "You have specified a mini-batch size", UserWarning)
        model = sb3.PPO(
            "MlpPolicy", venv, seed=seed, device="cpu", verbose=0, policy_kwargs=policy_kwargs, **hp
        )
    # A logger of our own, writing nowhere: SB3's default makes an empty folder
    # tempdir/SB3-<time> at every learn() call, and prhea keeps its own progress.csv
    from stable_baselines3.common.logger import Logger

    model.set_logger(Logger(folder=None, output_formats=[]))
    return model


# PyTorch threads of a PPO training: one, so that a grid's results do not depend on how
# many jobs share the cores (SB3's numbers differ between thread counts). A 20,000-step
# Hopper-v5 job took 448 s on 2 threads against 50 s on 1 here, beside other jobs.
PPO_THREADS = 1


def train_ppo(
    env_id: str,
    seed: int,
    budget: int,
    run_dir: Path,
    progress: Callable[[int], None] | None = None,
    env_kwargs: dict[str, Any] | None = None,
    overrides: dict[str, Any] | None = None,
    checkpoint_every_s: float = CHECKPOINT_EVERY_S,
) -> bool:
    """Train PPO for `budget` env steps; writes `run_dir/config.json`, `progress.csv` (a
    row per finished training episode, as p-RHEA's) and, once done, the weights `ppo.npz`.

    Every `checkpoint_every_s` (at the start of a rollout) and when SIGINT or SIGTERM asks
    it to stop, the whole training state goes to `ppo-checkpoint.npz`; a call on a run
    directory that holds one goes on from it, to the same weights as a run never stopped.
    PyTorch runs on one thread (`PPO_THREADS`), whatever the job's share of the cores:
    its results differ between thread counts, and the Zoo's small networks train several
    times slower on two threads than on one here. `overrides` replace some of the Zoo's
    settings (for tests). Returns True once the budget is spent, False when a stop signal
    ended it first."""
    sb3, torch = _sb3()
    from stable_baselines3.common.callbacks import BaseCallback

    torch.set_num_threads(PPO_THREADS)
    hp = {**hyperparameters(env_id), **(overrides or {})}
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    config = {
        "env_id": env_id,
        "seed": seed,
        "budget": budget,
        "hyperparameters": hp,
        "env_kwargs": dict(env_kwargs or {}),
    }
    saved = _read_checkpoint(run_dir / CHECKPOINT, config)
    atomic_write_bytes(run_dir / "config.json", json.dumps({"config": config}, indent=2).encode())
    venv = _training_env(env_id, hp, config["env_kwargs"])
    venv.seed(seed)
    model = _build(env_id, venv, hp, seed)
    progress_csv = run_dir / "progress.csv"
    counters = {"episodes": 0, "wall_s": 0.0}
    if saved is None:
        atomic_write_bytes(progress_csv, (",".join(PROGRESS_COLUMNS) + "\n").encode())
    else:
        counters = _restore_training(model, venv, *saved)
        keep_rows(progress_csv, ",".join(PROGRESS_COLUMNS), counters["episodes"])
    started = clock.running() - counters["wall_s"]
    state = {"saved_at": clock.running(), "stop": False, "stopped": False}

    def save() -> None:
        counters["wall_s"] = round(clock.running() - started, 3)
        _save_training(run_dir / CHECKPOINT, config, model, venv, counters)
        state["saved_at"] = clock.running()

    class Progress(BaseCallback):
        def _on_rollout_start(self) -> None:
            # between rollouts the state is whole: the rollout buffer is empty
            if state["stop"] or clock.running() - state["saved_at"] >= checkpoint_every_s:
                save()
                state["stopped"] = state["stop"]

        def _on_step(self) -> bool:
            for info in self.locals["infos"]:
                if "episode" in info:
                    counters["episodes"] += 1
                    steps, wall = self.num_timesteps, round(clock.running() - started, 3)
                    row = (steps, steps, wall, info["episode"]["r"], counters["episodes"])
                    with open(progress_csv, "a") as f:
                        f.write(",".join(map(str, (*row, info["episode"]["l"]))) + "\n")
            if progress is not None:
                progress(self.num_timesteps)
            return not state["stopped"]

    def request_stop(signum, frame) -> None:
        state["stop"] = True

    try:
        with handling(request_stop):
            model.learn(
                budget - model.num_timesteps, callback=Progress(), reset_num_timesteps=False
            )
        if state["stopped"]:
            return False
        wall = round(clock.running() - started, 3)
        save_ppo(run_dir / FILENAME, env_id, model, venv, hp, seed, config["env_kwargs"], wall)
        (run_dir / CHECKPOINT).unlink(missing_ok=True)
        return True
    finally:
        venv.close()


def _training_env(env_id: str, hp: dict[str, Any], env_kwargs: dict[str, Any]):
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    # The Zoo normalises the rewards with the task's own discount
    return VecNormalize(
        DummyVecEnv([lambda: Monitor(make_env(env_id, **env_kwargs))] * int(hp.get("n_envs", 1))),
        gamma=float(hp.get("gamma", 0.99)),
    )


def _wrapper(env, kind):
    """The wrapper of type `kind` in `env`'s chain."""
    while not isinstance(env, kind):
        env = env.env
    return env


def _save_training(
    path: Path, config: dict[str, Any], model, venv, counters: dict[str, Any]
) -> None:
    """Everything a rollout reads, taken between two rollouts: the networks, Adam's state,
    the normalisers, the last observations, each env mid-episode (every MjData array the
    model sizes, its step count, its episode's rewards so far, its reset generator) and the
    torch, NumPy and Python generators that PPO samples from."""
    import random

    import torch
    from gymnasium.wrappers import TimeLimit
    from stable_baselines3.common.monitor import Monitor

    arrays = {f"policy/{k}": v.detach().cpu().numpy() for k, v in model.policy.state_dict().items()}
    optimizer = model.policy.optimizer.state_dict()
    for index, slots in optimizer["state"].items():
        for name, value in slots.items():
            arrays[f"opt/{index}/{name}"] = value.detach().cpu().numpy()
    arrays["last_obs"] = np.asarray(model._last_obs)
    arrays["last_episode_starts"] = np.asarray(model._last_episode_starts)
    arrays["last_original_obs"] = np.asarray(model._last_original_obs)
    for name in ("obs_rms", "ret_rms"):
        rms = getattr(venv, name)
        arrays[f"{name}/mean"] = np.asarray(rms.mean, dtype=np.float64)
        arrays[f"{name}/var"] = np.asarray(rms.var, dtype=np.float64)
        arrays[f"{name}/count"] = np.asarray(rms.count, dtype=np.float64)
    arrays["vecnormalize/returns"] = np.asarray(venv.returns)
    arrays["vecnormalize/old_obs"] = np.asarray(venv.old_obs)
    arrays["vecnormalize/old_reward"] = np.asarray(venv.old_reward)
    arrays["rng/torch"] = torch.get_rng_state().numpy()
    _, keys, pos, has_gauss, cached_gaussian = np.random.get_state()
    arrays["rng/numpy"] = np.asarray(keys)
    version, python_state, gauss_next = random.getstate()
    arrays["rng/python"] = np.asarray(python_state, dtype=np.int64)
    envs = []
    for i, env in enumerate(venv.venv.envs):
        data = env.unwrapped.data
        for name in fixed_size_fields(env.unwrapped.model):
            arrays[f"env{i}/data/{name}"] = np.array(getattr(data, name))
        monitor = _wrapper(env, Monitor)
        envs.append(
            {
                "elapsed_steps": int(_wrapper(env, TimeLimit)._elapsed_steps),
                "rewards": [float(r) for r in monitor.rewards],
                "total_steps": int(monitor.total_steps),
                "reset_rng": checkpoint.rng_state(env.unwrapped.np_random),
            }
        )
    header = {
        "kind": "ppo-training",
        "env_id": config["env_id"],
        "config": config,
        "num_timesteps": int(model.num_timesteps),
        "n_updates": int(model._n_updates),
        "counters": counters,
        "optimizer_groups": optimizer["param_groups"],
        "rng": {
            "numpy": {"pos": int(pos), "has_gauss": int(has_gauss), "cached": cached_gaussian},
            "python": {"version": version, "gauss_next": gauss_next},
        },
        "envs": envs,
    }
    checkpoint.save(path, header, arrays)


def _read_checkpoint(path: Path, config: dict[str, Any]):
    """The (header, arrays) of a PPO checkpoint for this very training, or None where there
    is none; a checkpoint of other settings is an error."""
    if not path.exists():
        return None
    header, arrays = checkpoint.load(path)
    if header.get("kind") != "ppo-training":
        raise checkpoint.CheckpointError(f"{path} is no PPO training checkpoint")
    saved = header.get("config")
    if saved != json.loads(json.dumps(config)):
        changed = sorted(k for k in config if saved is None or saved.get(k) != config[k])
        raise checkpoint.CheckpointError(
            f"{path} was written with other settings ({', '.join(changed)}); "
            "remove it to train from scratch"
        )
    return header, arrays


def _restore_training(model, venv, header: dict[str, Any], arrays: dict[str, np.ndarray]):
    """Put `_save_training`'s state back into a freshly built model and env."""
    import random

    import torch
    from gymnasium.wrappers import TimeLimit
    from stable_baselines3.common.monitor import Monitor

    try:
        venv.reset()  # the wrappers need one; everything it changed is overwritten below
        policy = {
            k.removeprefix("policy/"): torch.from_numpy(v.copy())
            for k, v in arrays.items()
            if k.startswith("policy/")
        }
        model.policy.load_state_dict(policy)
        slots: dict[int, dict[str, Any]] = {}
        for key, value in arrays.items():
            if key.startswith("opt/"):
                _, index, name = key.split("/")
                slots.setdefault(int(index), {})[name] = torch.from_numpy(value.copy())
        groups = [
            {**g, "betas": tuple(g["betas"])} if "betas" in g else g
            for g in header["optimizer_groups"]
        ]
        model.policy.optimizer.load_state_dict({"state": slots, "param_groups": groups})
        model.num_timesteps = int(header["num_timesteps"])
        model._n_updates = int(header["n_updates"])
        model._last_obs = arrays["last_obs"].copy()
        model._last_episode_starts = arrays["last_episode_starts"].copy()
        model._last_original_obs = arrays["last_original_obs"].copy()
        for name in ("obs_rms", "ret_rms"):
            rms = getattr(venv, name)
            rms.mean = arrays[f"{name}/mean"].copy()
            rms.var = arrays[f"{name}/var"].copy()
            rms.count = float(arrays[f"{name}/count"])
        venv.returns = arrays["vecnormalize/returns"].copy()
        venv.old_obs = arrays["vecnormalize/old_obs"].copy()
        venv.old_reward = arrays["vecnormalize/old_reward"].copy()
        torch.set_rng_state(torch.from_numpy(arrays["rng/torch"].copy()))
        numpy_rng = header["rng"]["numpy"]
        np.random.set_state(
            (
                "MT19937",
                arrays["rng/numpy"].astype(np.uint32),
                numpy_rng["pos"],
                numpy_rng["has_gauss"],
                numpy_rng["cached"],
            )
        )
        python_rng = header["rng"]["python"]
        random.setstate(
            (
                python_rng["version"],
                tuple(int(x) for x in arrays["rng/python"]),
                python_rng["gauss_next"],
            )
        )
        if len(header["envs"]) != len(venv.venv.envs):
            raise ValueError("another number of envs")
        for i, (env, saved) in enumerate(zip(venv.venv.envs, header["envs"], strict=True)):
            data = env.unwrapped.data
            for name in fixed_size_fields(env.unwrapped.model):
                target, value = getattr(data, name), arrays[f"env{i}/data/{name}"]
                if target.shape != value.shape:
                    raise ValueError(f"env{i}/data/{name} has shape {value.shape}")
                target[...] = value
            _wrapper(env, TimeLimit)._elapsed_steps = int(saved["elapsed_steps"])
            monitor = _wrapper(env, Monitor)
            monitor.rewards = [float(r) for r in saved["rewards"]]
            monitor.total_steps = int(saved["total_steps"])
            env.unwrapped.np_random = checkpoint.restore_rng(saved["reset_rng"])
        return {
            "episodes": int(header["counters"]["episodes"]),
            "wall_s": float(header["counters"]["wall_s"]),
        }
    except (KeyError, ValueError, TypeError, RuntimeError) as exc:
        if isinstance(exc, checkpoint.CheckpointError):
            raise
        raise checkpoint.CheckpointError(
            f"PPO checkpoint does not fit this env or is incomplete ({exc})"
        ) from None


def save_ppo(
    path: Path,
    env_id: str,
    model,
    venv,
    hp: dict[str, Any],
    seed: int,
    env_kwargs: dict[str, Any] | None = None,
    wall_s: float | None = None,
) -> None:
    """The policy's tensors and the observation statistics, npz + JSON, no pickle;
    `wall_s`: the training's wall seconds, resumes included (the report's job time)."""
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
        "wall_s": wall_s,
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
        actions, rewards, started = [], [], clock.running()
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
            wall_s=clock.running() - started,
        )

    def close(self) -> None:
        self.env.close()


def read_progress(path: Path) -> list[dict[str, float]]:
    """progress.csv rows as dicts (for tests and reports)."""
    with open(path) as f:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(f)]
