"""p-RHEA training (Algorithm 1): plan -> act in the real env -> store -> learn, repeated.

Each cycle plans from the real env's state with the learned prior, executes
T = max(1, floor(L*/2)) steps of the best sequence in the real Gymnasium env (checking every
reward against the planner's prediction), stores the T (state, action, R_t) samples, and runs
NT minibatch updates once the buffer holds V_start samples. Episodes end at a terminal state
or at the env's own time limit (`max_episode_steps`: 1000 on the paper's tasks, its L). The
budget counts simulator steps spent planning.

A run directory holds `config.json`, `progress.csv` (one row per finished episode),
TensorBoard event files (`prhea.events`), `checkpoint.npz` (`prhea.checkpoint`) and
`curve.png`. Checkpoints are written atomically every `checkpoint_every_cycles` cycles or
`checkpoint_every_minutes`, and on SIGINT/SIGTERM; `resume` continues exactly where the
checkpoint stopped.
"""

from __future__ import annotations

import csv
import dataclasses
import gc
import io
import json
import math
import os
import warnings
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from gymnasium.wrappers import TimeLimit

from prhea import checkpoint, clock
from prhea.buffer import ReplayBuffer
from prhea.config import LearnConfig, MemoryBoundError, PlannerConfig, default_budget
from prhea.events import ScalarWriter
from prhea.files import atomic_write_bytes, directory_kind, keep_rows, save_png
from prhea.learner import make_learner
from prhea.locks import DirectoryLock
from prhea.mlp import LEAK, mlp_forward, param_shapes
from prhea.planner import Planner, PlanResult, available_memory, gibibytes
from prhea.play import check_reward, episode_limit
from prhea.prior import LearnedPrior
from prhea.sim import make_env, make_forward_model
from prhea.sim.userenv import env_files
from prhea.stopping import handling

# Draw curve.png when the run stops and, while it runs, every this many seconds: the first
# draw imports matplotlib (about 1 s) and each draw takes 0.15-0.3 s, which at the former 30 s
# (and a draw at the first episode) was 2% of a 2M-step InvertedPendulum run's wall time.
CURVE_EVERY_S = 120.0

PROGRESS_COLUMNS = (
    "sim_steps",
    "executed_steps",
    "wall_s",
    "score",
    "episode",
    "length",
    "policy_loss",
    "value_loss",
    "sim_steps_per_s",
    "learn_s",
)


def _check_env_files(run_dir: Path, recorded: dict[str, str] | None, env_kwargs: dict) -> None:
    """Refuse to resume a run whose model file (`xml_file`) was edited since it trained:
    its networks and buffer hold the old physics (a run from before the files were
    recorded is taken as it is)."""
    if recorded is None:
        return
    now = env_files(env_kwargs)
    for key in sorted({*recorded, *now}):
        if recorded.get(key) != now.get(key):
            raise checkpoint.CheckpointError(
                f"{run_dir} trained with {key} {env_kwargs.get(key)!r}, which was edited (or "
                "removed) since; put it back as it was, or train a new run"
            )


@dataclass(frozen=True)
class TrainConfig:
    """Everything that determines a training run (Table IV defaults).

    It is flat, so that a run's config.json is one flat object (old runs' files load: a
    field they lack takes its default), and built from the planner's and the learner's
    configs: their fields appear here under the same names, with their defaults (except
    NG = 5, p-RHEA's), and `planner_config()` / `learn_config()` take them back out.
    """

    env_id: str
    seed: int = 0
    budget: int = 0
    """Simulator steps spent planning; 0 means the paper's (10M, or 50M for Ant,
    HalfCheetah, Humanoid and Swimmer)."""
    horizon: int = PlannerConfig.horizon
    generations: int = 5
    population_size: int | None = PlannerConfig.population_size
    gamma: float = PlannerConfig.gamma
    reward_scale: float = PlannerConfig.reward_scale
    value_weight: float = PlannerConfig.value_weight
    sigma_scale: float = PlannerConfig.sigma_scale
    optimizer: str = PlannerConfig.optimizer
    knots: int | None = PlannerConfig.knots
    interpolation: str = PlannerConfig.interpolation
    temperature: float | None = PlannerConfig.temperature
    elites: int | None = PlannerConfig.elites
    noise_beta: float | None = PlannerConfig.noise_beta
    elite_keep: float | None = PlannerConfig.elite_keep
    population_decay: float | None = PlannerConfig.population_decay
    momentum: float | None = PlannerConfig.momentum
    buffer_size: int = 20_000
    replay_start: int = 5_000
    batch_size: int = LearnConfig.batch_size
    updates_per_cycle: int = LearnConfig.updates_per_cycle
    learning_rate: float = LearnConfig.learning_rate
    rms_decay: float = LearnConfig.rms_decay
    rms_eps: float = LearnConfig.rms_eps
    max_grad_norm: float = LearnConfig.max_grad_norm
    max_episode_steps: int | None = None
    """A training episode's length limit. None: the env's own time limit (its spec's
    `max_episode_steps`: 1000 on the paper's tasks, the paper's L; 1000 where the env has
    none)."""
    checkpoint_every_cycles: int = 500
    checkpoint_every_minutes: float = 5.0
    env_kwargs: dict[str, Any] = dataclasses.field(default_factory=dict)
    """Keyword arguments of `gymnasium.make(env_id, ...)` (`--env-kwargs`)."""
    value_target_tau: float | None = None
    """Not in the paper. None: the value targets bootstrap from the V(s_L) that planning
    maximised (Algorithm 1, line 18). A rate in (0, 1]: they bootstrap from a lagged copy of
    the value network instead, moved toward the learned one by this fraction after each
    learning cycle, while planning scores with the learned one (a second estimator, as in
    double Q-learning, against the planner's bias toward states V overrates)."""
    value_target_steps: int | None = None
    """Not in the paper. None: the value targets are the returns of the executed plan
    (Algorithm 1, line 18), bootstrapped from the V(s_L) that planning maximised. N: the
    n-step returns of what the env executed, R_t = sum_{k<N} gamma^k c r_{t+k} + gamma^N
    V(s_{t+N}), with V at the state the agent actually reached N steps later (as MuZero's
    value targets); a sample enters the buffer once its N steps are done. At an episode's
    end the window is cut: no bootstrap after a terminal state, V of the last state after a
    time limit. With `value_target_tau` the bootstrap is the lagged network's."""

    def __post_init__(self) -> None:
        if self.budget < 0:
            raise ValueError(f"budget must be >= 0, got {self.budget}")
        for name in (
            "buffer_size", "batch_size", "updates_per_cycle", "max_episode_steps",
            "checkpoint_every_cycles",
        ):  # fmt: skip
            if getattr(self, name) is not None and getattr(self, name) < 1:
                raise ValueError(f"{name.replace('_', '-')} must be >= 1")
        if not self.checkpoint_every_minutes > 0:  # also refuses NaN
            raise ValueError("checkpoint-every-minutes must be > 0")
        if not 0 <= self.replay_start <= self.buffer_size:
            raise ValueError(
                f"replay-start ({self.replay_start}) must be between 0 and the buffer size "
                f"({self.buffer_size})"
            )
        if self.batch_size > self.buffer_size:  # each update would cost many buffers' worth
            raise ValueError(
                f"batch-size ({self.batch_size}) must be at most the buffer size "
                f"({self.buffer_size})"
            )
        if self.value_target_tau is not None and not 0 < self.value_target_tau <= 1:
            raise ValueError(f"value-target-tau must be in (0, 1], got {self.value_target_tau}")
        if self.value_target_steps is not None and self.value_target_steps < 1:
            raise ValueError(f"value-target-steps must be >= 1, got {self.value_target_steps}")
        self.planner_config()  # validates the planner settings
        self.learn_config()  # and the learner's

    @property
    def total_budget(self) -> int:
        return self.budget or default_budget(self.env_id)

    def planner_config(self) -> PlannerConfig:
        return _subset(PlannerConfig, self)

    def learn_config(self) -> LearnConfig:
        return _subset(LearnConfig, self)


def _subset(cls: type, source: Any) -> Any:
    """A `cls` dataclass from the same-named fields of `source` (TrainConfig is flat)."""
    return cls(**{f.name: getattr(source, f.name) for f in dataclasses.fields(cls)})


@dataclass
class Counters:
    """Progress that a checkpoint must carry."""

    sim_steps: int = 0
    executed_steps: int = 0
    cycles: int = 0
    episodes: int = 0
    wall_s: float = 0.0
    episode_return: float = 0.0
    episode_length: int = 0
    updates: int = 0
    learn_s: float = 0.0
    """Wall seconds spent in the network updates."""
    policy_loss: float = math.nan
    value_loss: float = math.nan


@contextmanager
def _stop_on_signals() -> Iterator[Callable[[], bool]]:
    """While active, SIGINT/SIGTERM set a flag instead of killing; yields its reader."""
    flag = {"stop": False}

    def handler(signum, frame) -> None:
        flag["stop"] = True

    with handling(handler):
        yield lambda: flag["stop"]


# Settings a config.json may hold otherwise than the checkpoint: the budget (a resume's
# --budget writes it before the next checkpoint) and how often checkpoints are written,
# which changes no result (`prhea bench --training` writes none in its copy of a run)
UNRECORDED_SETTINGS = {"budget", "checkpoint_every_cycles", "checkpoint_every_minutes"}


def _check_config_matches(run_dir: Path, saved: dict, recorded: dict | None) -> None:
    """Refuse a config.json whose settings differ from those the checkpoint recorded (an
    edit by hand): the run would go on with settings it did not train with. The
    `UNRECORDED_SETTINGS` may differ. A setting that one of them lacks stands for its
    default, as for a run of a prhea version before the setting existed (an option added
    by hand is refused, as a changed one is)."""
    if not isinstance(recorded, dict):
        return  # a checkpoint older than the record
    defaults = {}
    for f in dataclasses.fields(TrainConfig):
        if f.default is not dataclasses.MISSING:
            defaults[f.name] = f.default
        elif f.default_factory is not dataclasses.MISSING:
            defaults[f.name] = f.default_factory()
    # the settings both hold, and those one of them lacks that have a default
    keys = set(saved) & set(recorded) | (set(saved) ^ set(recorded)) & set(defaults)
    changed = []
    for key in sorted(keys - UNRECORDED_SETTINGS):
        now, then = saved.get(key, defaults.get(key)), recorded.get(key, defaults.get(key))
        if not _same_setting(key, now, then, saved.get("env_id")):
            changed.append(f"{key} {json.dumps(then)} -> {json.dumps(now)}")
    if changed:
        raise checkpoint.CheckpointError(
            f"{run_dir}/config.json does not match the run its checkpoint recorded "
            f"({', '.join(changed)}): it was edited; put the recorded settings back, or start "
            "a new run for new ones"
        )


def _same_setting(key: str, a: Any, b: Any, env_id: Any) -> bool:
    if json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True):
        return True
    if key == "max_episode_steps" and (a is None) != (b is None):
        # older runs recorded the env's own time limit as a number; now None stands for it
        import gymnasium

        from prhea.play import episode_limit

        try:
            limit = episode_limit(None, gymnasium.spec(env_id))
        except Exception:  # an id that no longer resolves: not the same then
            return False
        return (b if a is None else a) == limit
    return False


def check_buffer_memory(buffer_size: int, obs_dim: int, action_dim: int) -> None:
    """Refuse a replay buffer (float32 observations, actions and value targets) that would
    not fit in the free memory."""
    needed = 4 * buffer_size * (obs_dim + action_dim + 1)
    if needed > available_memory():
        raise MemoryBoundError(
            f"a replay buffer of {buffer_size} samples needs {gibibytes(needed)}, more "
            f"than the {gibibytes(available_memory())} free; lower the buffer size"
        )


class Trainer:
    """One training run in `run_dir`: `Trainer.create(...)` or `Trainer.resume(...)`."""

    def __init__(
        self,
        config: TrainConfig,
        run_dir: Path,
        threads: int | None = None,
        learner: str = "auto",
        *,
        fresh: bool = True,
    ) -> None:
        """`fresh=False` (`resume`) skips drawing the initial weights, which the checkpoint's
        replace: JAX compiles their initialisers afresh in every process (2.1 of the 4.6 s
        of CPU that resuming a finished run took here, docs/benchmarks.md)."""
        self.config = config
        self.run_dir = Path(run_dir)
        self.env = make_env(config.env_id, **config.env_kwargs)
        self.episode_steps = config.max_episode_steps or episode_limit(self.env)
        self.model = make_forward_model(self.env, threads)
        self.obs_dim, self.action_dim = self.model.obs_dim, self.model.action_dim
        seeds = np.random.SeedSequence(config.seed).spawn(3)
        self.planner_rng, self.policy_rng, self.batch_rng = (
            np.random.default_rng(s) for s in seeds
        )
        if fresh:
            # JAX is imported here, not with the module: the commands that only read a
            # TrainConfig (a grid's checks, `prhea experiment --status`) skip it
            import jax

            from prhea.nets import init_params

            params = init_params(jax.random.key(config.seed), self.obs_dim, self.action_dim)
        else:  # placeholders of the right shapes, which `_load_state` overwrites
            shapes = param_shapes(self.obs_dim, self.action_dim)
            params = {name: np.zeros(shape, np.float32) for name, shape in shapes.items()}
        try:
            self.learner = make_learner(
                params,
                config.learn_config(),
                learner,
                threads=min(2, self.model.threads),
                pool=getattr(self.model, "pool", None),  # the native kernel's, where it runs
            )
        except BaseException:
            self.model.close()
            self.env.close()
            raise
        try:
            check_buffer_memory(config.buffer_size, self.obs_dim, self.action_dim)
        except MemoryBoundError:
            self.model.close()
            self.learner.close()
            self.env.close()
            raise
        self.buffer = ReplayBuffer(config.buffer_size, self.obs_dim, self.action_dim)
        self.counters = Counters()
        self.prior = LearnedPrior(
            self.learner.params, self.policy_rng, lambda: len(self.buffer) >= config.replay_start
        )
        try:  # the planner refuses settings that would not fit in memory
            self.planner = Planner(
                self.model, config.planner_config(), self.planner_rng, self.prior
            )
        except BaseException:
            self.model.close()
            self.learner.close()
            self.env.close()
            raise
        self._writer = None
        self._lock: DirectoryLock | None = None  # held by create() and resume() until close()
        self._curve_drawn = -math.inf  # run() starts the clock
        self.last_score: float | None = None
        # the lagged value network of `value_target_tau` (float64, like the planner's nets)
        self.target_value: dict[str, np.ndarray] | None = None
        if config.value_target_tau is not None:
            self.target_value = _value_params(self.learner.params)
        # `value_target_steps`: the episode's executed steps whose n-step target is not
        # known yet (observations, actions, rewards), which enter the buffer later
        self.pending = _Pending.empty(self.obs_dim, self.action_dim)

    @property
    def params(self) -> dict[str, np.ndarray]:
        """The networks' current parameters."""
        return self.learner.params

    # -- run directory -------------------------------------------------------------------------
    @classmethod
    def create(
        cls,
        config: TrainConfig,
        run_dir: Path,
        threads: int | None = None,
        learner: str = "auto",
    ) -> Trainer:
        run_dir = Path(run_dir)
        if (kind := directory_kind(run_dir)) not in (None, "a training run"):
            raise FileExistsError(f"{run_dir} is {kind}; give the run a directory of its own")
        existed = run_dir.exists()
        lock = DirectoryLock(run_dir, "run directory")
        try:
            if (run_dir / checkpoint.FILENAME).exists():
                raise FileExistsError(f"{run_dir} already holds a run; use --resume {run_dir}")
            trainer = cls(config, run_dir, threads, learner)
        except BaseException:
            if existed:
                lock.release()
            else:  # a run refused before it started leaves no directory behind
                lock.remove()
            raise
        trainer._lock = lock
        trainer._write_config()
        atomic_write_bytes(run_dir / "progress.csv", (",".join(PROGRESS_COLUMNS) + "\n").encode())
        trainer.env.reset(seed=config.seed)
        return trainer

    @classmethod
    def resume(
        cls,
        run_dir: Path,
        threads: int | None = None,
        budget: int | None = None,
        learner: str = "auto",
        cadence: dict[str, float] | None = None,
    ) -> Trainer:
        """Continue the run in `run_dir`; `budget`, `threads`, `learner` and `cadence` (new
        `checkpoint_every_cycles` / `checkpoint_every_minutes`) may differ from its own."""
        run_dir = Path(run_dir)
        if not (run_dir / "config.json").exists():
            raise checkpoint.CheckpointError(
                f"{run_dir} holds no training run to resume (no config.json)"
            )
        lock = DirectoryLock(run_dir, "run directory")
        try:
            trainer = cls._resume_locked(run_dir, threads, budget, learner, cadence or {})
        except BaseException:
            lock.release()
            raise
        trainer._lock = lock
        return trainer

    @classmethod
    def _resume_locked(
        cls,
        run_dir: Path,
        threads: int | None,
        budget: int | None,
        learner: str,
        cadence: dict[str, float],
    ) -> Trainer:
        try:
            payload = json.loads((run_dir / "config.json").read_text())
            saved = payload["config"]
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise checkpoint.CheckpointError(
                f"{run_dir} has no readable config.json ({exc})"
            ) from None
        if not isinstance(saved, dict):
            raise checkpoint.CheckpointError(
                f"{run_dir}/config.json is invalid (its config is not a table of settings)"
            )
        header, arrays = checkpoint.load(run_dir)
        if header.get("kind") != "training":
            raise checkpoint.CheckpointError(f"{run_dir} holds a weights-only checkpoint")
        _check_config_matches(run_dir, saved, header.get("config"))
        _check_env_files(run_dir, payload.get("env_files"), saved.get("env_kwargs") or {})
        try:
            ran_with = TrainConfig(**saved).total_budget
            if budget is not None:
                saved = {**saved, "budget": budget}
            unknown = set(cadence) - {"checkpoint_every_cycles", "checkpoint_every_minutes"}
            if unknown:
                raise TypeError(f"not a checkpoint cadence: {', '.join(sorted(unknown))}")
            changed = {k: v for k, v in cadence.items() if saved.get(k) != v}
            config = TrainConfig(**{**saved, **cadence})
        except (TypeError, ValueError) as exc:
            raise checkpoint.CheckpointError(f"{run_dir}/config.json is invalid ({exc})") from None
        if header.get("versions", {}).get("mujoco") != checkpoint.versions()["mujoco"]:
            warnings.warn(
                f"{run_dir} was written with MuJoCo {header.get('versions', {}).get('mujoco')}; "
                "the resumed run will not repeat an uninterrupted one exactly",
                stacklevel=2,
            )
        trainer = cls(config, run_dir, threads, learner, fresh=False)
        # after the trainer is made, so that every BLAS it uses is loaded and listed
        differs = checkpoint.numerics_differ(header.get("numerics"))  # (older ones lack it)
        if differs is not None:
            warnings.warn(
                f"{run_dir} was written on a machine whose arithmetic differs ({differs}); "
                "the resumed run goes on correctly but will not repeat an uninterrupted one "
                "bit for bit",
                stacklevel=2,
            )
        try:
            checkpoint.check_task(header, config.env_id, trainer.obs_dim, trainer.action_dim)
            trainer._load_state(header, arrays)
        except BaseException:
            trainer.close()
            raise
        # A run stops at the end of the first cycle that reaches its budget, a little past
        # it; given its own budget (or any up to where it stopped) it has nothing left to do.
        # A smaller one cannot be undone.
        done = trainer.counters.sim_steps
        if budget is not None and trainer.config.total_budget < min(done, ran_with):
            trainer.close()
            raise checkpoint.CheckpointError(
                f"--budget {budget} is below the {done} simulator steps {run_dir} has done"
            )
        if budget is not None or changed:  # the next plain --resume keeps them
            trainer._write_config()
        return trainer

    def _write_config(self) -> None:
        payload = {
            "config": dataclasses.asdict(self.config),
            "versions": checkpoint.versions(),
            "env_files": env_files(self.config.env_kwargs),
        }
        atomic_write_bytes(self.run_dir / "config.json", json.dumps(payload, indent=2).encode())

    # -- the loop ------------------------------------------------------------------------------
    def run(
        self,
        progress: Callable[[Counters, float], None] | None = None,
        stop_after_cycles: int | None = None,
    ) -> Counters:
        """Train until the budget is spent (or `stop_after_cycles` more cycles, for tests).

        Returns the counters; a SIGINT/SIGTERM checkpoints and returns early."""
        c, cfg = self.counters, self.config
        started = last_checkpoint = clock.running()
        self._curve_drawn = started
        wall_at_start, cycles_at_start = c.wall_s, c.cycles
        # The objects made so far (JAX's, Gymnasium's, MuJoCo's: about 150,000) stay out of
        # the garbage collector's full passes while the loop runs: one took 0.11 s, 2.6% of a
        # 4.3-s stretch of InvertedPendulum training; the loop's own objects are still
        # collected as before.
        gc.freeze()
        try:
            with _stop_on_signals() as stop_requested:
                while c.sim_steps < cfg.total_budget:
                    if (
                        stop_after_cycles is not None
                        and c.cycles - cycles_at_start >= stop_after_cycles
                    ):
                        break
                    self._cycle()
                    c.wall_s = wall_at_start + clock.running() - started
                    if progress is not None:
                        progress(c, (c.sim_steps) / max(c.wall_s, 1e-9))
                    due = c.cycles % cfg.checkpoint_every_cycles == 0 or (
                        clock.running() - last_checkpoint > 60 * cfg.checkpoint_every_minutes
                    )
                    if stop_requested():
                        break
                    if due:
                        self.save()
                        last_checkpoint = clock.running()
                self.save()  # under the flag too, so that a second signal cannot cut it short
                self.draw_curve()
        finally:  # an error in a cycle must not keep the lock, threads or env
            self.close()
            gc.unfreeze()
        return c

    def _cycle(self) -> None:
        """Algorithm 1 for one cycle: plan, execute T steps, store, learn."""
        c, cfg = self.counters, self.config
        data = self.env.unwrapped.data
        plan = self.planner.plan(self.model.capture(data))
        c.sim_steps += plan.sim_steps
        c.cycles += 1
        steps = max(1, plan.length // 2)
        observations, rewards = [], []
        executed = 0
        episode_over = terminated = False
        for t in range(steps):
            observations.append(self.model.observation(self.model.capture(data)))
            _, reward, terminated, _, _ = self.env.step(plan.actions[t])
            check_reward(reward, plan.rewards[t], f"cycle {c.cycles}, step {t}")
            rewards.append(float(reward))
            executed += 1
            c.executed_steps += 1
            c.episode_length += 1
            c.episode_return += float(reward)
            if terminated or c.episode_length >= self.episode_steps:
                episode_over = True
                break
        if cfg.value_target_steps is None:
            returns = self._value_targets(plan)
            self.buffer.add(np.array(observations), plan.actions[:executed], returns[:executed])
        else:
            self.pending = self.pending.extend(
                np.array(observations), plan.actions[:executed], np.array(rewards)
            )
            end = ("terminated" if terminated else "truncated") if episode_over else None
            self._store_n_step(self.model.observation(self.model.capture(data)), end)
        if episode_over:
            self._end_episode()
        else:
            self.planner.advance(executed)
        if len(self.buffer) >= cfg.replay_start:
            self._learn()

    def _value_targets(self, plan: PlanResult) -> np.ndarray:
        """The value targets R_t of the executed plan: the planner's, or with
        `value_target_tau` bootstrapped from the lagged value network at s_L (no bootstrap
        after a terminal state, nor before the value enters the fitness)."""
        if self.target_value is None or plan.terminated or not self.prior.value_active():
            return plan.returns
        final_value = float(self._lagged_value(plan.final_obs[None])[0])
        return self.planner.returns(plan.rewards[: plan.length], final_value)

    def _lagged_value(self, obs: np.ndarray) -> np.ndarray:
        t = self.target_value
        layers = tuple((t[f"value/w{i}"], t[f"value/b{i}"]) for i in (1, 2, 3))
        return mlp_forward(layers, obs, LEAK)[:, 0]

    def _store_n_step(
        self, next_obs: np.ndarray, end: Literal["terminated", "truncated"] | None
    ) -> None:
        """`value_target_steps`: move the pending steps whose N-step window is complete
        (all of them at an episode's `end`) into the buffer with their targets; `next_obs` is
        the state reached after the last executed step. (So the buffer reaches
        `replay_start`, and learning starts, up to N - 1 executed steps later than with the
        paper's targets.)"""
        cfg, pending = self.config, self.pending
        n, window = len(pending.rewards), cfg.value_target_steps
        count = n if end is not None else max(0, n - window + 1)
        if count == 0:
            return
        starts = np.arange(count)
        ends = np.minimum(starts + window, n)  # the state each target bootstraps from
        states = np.concatenate([pending.obs, next_obs[None]])[ends]
        tail = np.zeros(count)
        if self.prior.value_active():  # as the paper's targets: V only once it plans
            tail = (
                self._lagged_value(states)
                if self.target_value is not None
                else self.prior.nets.value(states)
            )
            if end == "terminated":
                tail[ends == n] = 0.0
        targets = n_step_returns(pending.rewards, count, window, tail, cfg.gamma, cfg.reward_scale)
        self.buffer.add(pending.obs[:count], pending.actions[:count], targets)
        self.pending = pending.drop(count)

    def _learn(self) -> None:
        cfg, c = self.config, self.counters
        started = clock.running()
        obs, actions, returns = self.buffer.sample(
            self.batch_rng, cfg.updates_per_cycle, cfg.batch_size
        )
        c.policy_loss, c.value_loss = self.learner.update(obs, actions, returns)
        self.prior.update(self.learner.params)
        if self.target_value is not None:
            tau, learned = cfg.value_target_tau, _value_params(self.learner.params)
            for name, value in self.target_value.items():
                value += tau * (learned[name] - value)
        c.updates += cfg.updates_per_cycle
        c.learn_s += clock.running() - started

    def _end_episode(self) -> None:
        c = self.counters
        c.episodes += 1
        row = {
            "sim_steps": c.sim_steps,
            "executed_steps": c.executed_steps,
            "wall_s": round(c.wall_s, 3),
            "score": c.episode_return,
            "episode": c.episodes,
            "length": c.episode_length,
            "policy_loss": c.policy_loss,
            "value_loss": c.value_loss,
            "sim_steps_per_s": round(c.sim_steps / max(c.wall_s, 1e-9), 1),
            "learn_s": round(c.learn_s, 3),
        }
        self._append_progress(row)
        self._tensorboard(row)
        self.last_score = c.episode_return
        c.episode_return, c.episode_length = 0.0, 0
        self.env.reset(seed=self.config.seed + c.episodes)
        self.planner.reset()
        if clock.running() - self._curve_drawn > CURVE_EVERY_S:
            self.draw_curve()

    def draw_curve(self) -> None:
        draw_curve(self.run_dir / "progress.csv", self.run_dir / "curve.png", self.config.env_id)
        self._curve_drawn = clock.running()

    def _append_progress(self, row: dict[str, Any]) -> None:
        line = io.StringIO()
        csv.writer(line, lineterminator="\n").writerow([row[k] for k in PROGRESS_COLUMNS])
        with open(self.run_dir / "progress.csv", "a") as f:
            f.write(line.getvalue())
            f.flush()
            os.fsync(f.fileno())

    def _tensorboard(self, row: dict[str, Any]) -> None:
        if self._writer is None:
            # purge_step drops events past the checkpoint after a resume
            self._writer = ScalarWriter(self.run_dir / "tb", purge_step=row["sim_steps"])
        for key in ("score", "length", "policy_loss", "value_loss", "sim_steps_per_s"):
            if np.isfinite(row[key]):
                self._writer.add_scalar(f"train/{key}", row[key], row["sim_steps"])
        self._writer.flush()

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None
        self.model.close()
        self.learner.close()
        self.env.close()
        if self._lock is not None:
            self._lock.release()
            self._lock = None

    # -- checkpoints ---------------------------------------------------------------------------
    def save(self) -> None:
        """Write the whole training state to `run_dir/checkpoint.npz`, atomically."""
        c = self.counters
        state = self.model.capture(self.env.unwrapped.data)
        arrays: dict[str, np.ndarray] = {
            f"params/{k}": np.asarray(v) for k, v in self.params.items()
        }
        leaves = self.learner.mean_squares()
        arrays.update({f"opt/{i:03d}": leaf for i, leaf in enumerate(leaves)})
        arrays.update(self.buffer.state())
        arrays.update({f"planner/{k}": v for k, v in self.planner.state_arrays().items()})
        if self.target_value is not None:
            arrays.update({f"target/{k}": v for k, v in self.target_value.items()})
        if self.config.value_target_steps is not None:
            arrays.update(self.pending.arrays())
        arrays.update({f"env/{k}": v for k, v in self.model.state_arrays(state).items()})
        header = {
            "kind": "training",
            "env_id": self.config.env_id,
            "obs_dim": self.obs_dim,
            "action_dim": self.action_dim,
            "config": dataclasses.asdict(self.config),
            "counters": dataclasses.asdict(c),
            "rng": {
                "planner": checkpoint.rng_state(self.planner_rng),
                "policy": checkpoint.rng_state(self.policy_rng),
                "batch": checkpoint.rng_state(self.batch_rng),
            },
            "progress_rows": c.episodes,
        }
        checkpoint.save(self.run_dir / checkpoint.FILENAME, header, arrays)

    def _load_state(self, header: dict[str, Any], arrays: dict[str, np.ndarray]) -> None:
        try:
            params = checkpoint.params_from(arrays, self.obs_dim, self.action_dim)
            # one mean square per parameter, in sorted-name order (docs/checkpoint-format.md)
            saved = [arrays[f"opt/{i:03d}"] for i in range(len(params))]
            for name, old in zip(sorted(params), saved, strict=True):
                if params[name].shape != old.shape:
                    raise checkpoint.CheckpointError("optimiser state does not match the networks")
            self.learner.load(params, saved)
            self.buffer.load(arrays)
            self.counters = Counters(**header["counters"])
            rngs = header["rng"]
            self.planner_rng.bit_generator.state = checkpoint.restore_rng(
                rngs["planner"]
            ).bit_generator.state
            self.policy_rng.bit_generator.state = checkpoint.restore_rng(
                rngs["policy"]
            ).bit_generator.state
            self.batch_rng.bit_generator.state = checkpoint.restore_rng(
                rngs["batch"]
            ).bit_generator.state
            if self.target_value is not None:
                self.target_value = {
                    name: np.array(arrays[f"target/{name}"], dtype=np.float64)
                    for name in self.target_value
                }
            if self.config.value_target_steps is not None:
                self.pending = _Pending.from_arrays(arrays, self.obs_dim, self.action_dim)
            planner = {k[8:]: v for k, v in arrays.items() if k.startswith("planner/")}
            self.planner.load_state_arrays(planner)
            state = self.model.state_from_arrays(
                {k.removeprefix("env/"): v for k, v in arrays.items() if k.startswith("env/")}
            )
            # reset with the episode's seed (the wrappers need a reset), then restore its state
            self.env.reset(seed=self.config.seed + self.counters.episodes)
            self.model.restore(self.env.unwrapped.data, state)
            _restore_time_limit(self.env, self.counters.episode_length)
            rows = int(header["progress_rows"])
        except (KeyError, ValueError, TypeError) as exc:
            if isinstance(exc, checkpoint.CheckpointError):
                raise
            raise checkpoint.CheckpointError(
                f"checkpoint does not fit this env or is incomplete ({exc})"
            ) from None
        self.prior.update(self.learner.params)
        keep_rows(self.run_dir / "progress.csv", ",".join(PROGRESS_COLUMNS), rows)


def _restore_time_limit(env: Any, steps: int) -> None:
    """Set the step count of the env's TimeLimit wrapper, the env's own counter, to the steps
    of the episode so far, as it was when the checkpoint was written. (Training ends its
    episodes itself, at its episode length limit, so the count changes no result.)"""
    while env is not None:
        if isinstance(env, TimeLimit):
            env._elapsed_steps = steps
        env = getattr(env, "env", None)


def learning_start(rows: list[dict[str, str]]) -> float | None:
    """The simulator steps at which learning started: the end of the last episode before
    the first one whose losses are recorded (progress.csv rows; None if none has them)."""
    for i, row in enumerate(rows):
        if np.isfinite(float(row["policy_loss"])):
            return float(rows[i - 1]["sim_steps"]) if i else 0.0
    return None


def draw_curve(progress_csv: Path, out: Path, env_id: str) -> None:
    """Episode score against simulator steps, written atomically as PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = list(csv.DictReader(progress_csv.open()))
    if not rows:
        return
    x = np.array([float(r["sim_steps"]) for r in rows])
    y = np.array([float(r["score"]) for r in rows])
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(x / 1e6, y, ".", alpha=0.35, label="episode score")
    if len(y) >= 5:
        window = max(5, len(y) // 20)
        smooth = np.convolve(y, np.ones(window) / window, mode="valid")
        ax.plot(x[window - 1 :] / 1e6, smooth, "-", label=f"mean of {window} episodes")
    start = learning_start(rows)
    if start is not None:
        ax.axvline(start / 1e6, color="grey", linestyle="--", linewidth=1, label="learning starts")
    ax.set_xlabel("simulator steps spent planning (millions)")
    ax.set_ylabel("training episode score (env reward units)")
    ax.set_title(f"p-RHEA training on {env_id}")
    ax.grid(alpha=0.3)
    ax.legend()
    save_png(fig, out)


def _value_params(params: dict[str, Any]) -> dict[str, np.ndarray]:
    """The value network's parameters, as float64 copies."""
    return {
        name: np.array(value, dtype=np.float64)
        for name, value in params.items()
        if name.startswith("value/")
    }


def n_step_returns(
    rewards: np.ndarray, count: int, window: int, tail: np.ndarray, gamma: float, scale: float
) -> np.ndarray:
    """R_i = sum_{k<m} gamma^k scale r_{i+k} + gamma^m tail[i], m = min(window, n - i), for
    the first `count` of n rewards: `tail[i]` is the value of the state m steps after i (0
    where none is to be added). (`Planner.returns` discounts a whole plan to its end; these
    windows end N steps on.)"""
    n = len(rewards)
    powers = gamma ** np.arange(window + 1)
    out = np.empty(count)
    for i in range(count):
        m = min(window, n - i)
        out[i] = scale * float(powers[:m] @ rewards[i : i + m]) + powers[m] * tail[i]
    return out


@dataclass(frozen=True)
class _Pending:
    """The executed steps of the current episode that wait for their n-step targets."""

    obs: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray

    @classmethod
    def empty(cls, obs_dim: int, action_dim: int) -> _Pending:
        return cls(np.empty((0, obs_dim)), np.empty((0, action_dim)), np.empty(0))

    def extend(self, obs: np.ndarray, actions: np.ndarray, rewards: np.ndarray) -> _Pending:
        return _Pending(
            np.concatenate([self.obs, obs]),
            np.concatenate([self.actions, actions]),
            np.concatenate([self.rewards, rewards]),
        )

    def drop(self, count: int) -> _Pending:
        return _Pending(self.obs[count:], self.actions[count:], self.rewards[count:])

    def arrays(self) -> dict[str, np.ndarray]:
        return {
            "pending/obs": self.obs,
            "pending/actions": self.actions,
            "pending/rewards": self.rewards,
        }

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray], obs_dim: int, action_dim: int) -> _Pending:
        obs, actions = arrays["pending/obs"], arrays["pending/actions"]
        rewards = arrays["pending/rewards"]
        if (
            obs.shape[1:] != (obs_dim,)
            or actions.shape[1:] != (action_dim,)
            or rewards.ndim != 1
            or not (len(obs) == len(actions) == len(rewards))
        ):
            raise checkpoint.CheckpointError("the pending n-step samples do not fit this env")
        return cls(
            np.array(obs, np.float64), np.array(actions, np.float64), np.array(rewards, np.float64)
        )
