"""Throughput of the planner against raw MuJoCo and the original's Gymnasium loop.

All three are measured in one run, on the states of a real RHEA episode, in simulator steps
per second (one simulator step is one env step, `frame_skip` MuJoCo steps):
- planner: full RHEA cycles (CMA-ES, forward model, rewards, fitness);
- raw MuJoCo: `mujoco.rollout` of the same number of NP x H sequences with the same threads,
  no rewards, no optimiser: the ceiling (random sequences of the planner's parametrisation:
  per-step Gaussian actions, or interpolated knots);
- Gymnasium loop: what the paper's original did, `set_state(qpos, qvel)` then `env.step` for
  each individual, one thread, stopping at terminal states.
The three are interleaved state by state so that machine noise hits them alike.
"""

from __future__ import annotations

import json
import shutil
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
from mujoco import rollout as mj_rollout

from prhea import clock
from prhea.config import PlannerConfig
from prhea.evaluate import PlannerAgent
from prhea.sim import SimState


@dataclass(frozen=True)
class BenchResult:
    env_id: str
    algo: str
    threads: int
    horizon: int
    population_size: int
    generations: int
    states: int
    planner: float
    raw: float
    gym_loop: float
    simulate_share: float
    optimizer: str = "cmaes"
    knots: int | None = None
    interpolation: str | None = None
    seed: int = 0
    backend: str = ""

    def as_dict(self) -> dict:
        return {
            "env": self.env_id,
            "algo": self.algo,
            "optimizer": self.optimizer,
            "knots": self.knots,
            "interpolation": self.interpolation,
            "seed": self.seed,
            "backend": self.backend,
            "threads": self.threads,
            "horizon": self.horizon,
            "population_size": self.population_size,
            "generations": self.generations,
            "states": self.states,
            "planner_steps_per_s": round(self.planner, 1),
            "raw_mujoco_steps_per_s": round(self.raw, 1),
            "gym_loop_steps_per_s": round(self.gym_loop, 1),
            "planner_vs_raw": round(self.planner / self.raw, 3),
            "planner_vs_gym_loop": round(self.planner / self.gym_loop, 3),
            "raw_vs_gym_loop": round(self.raw / self.gym_loop, 3),
            "planner_time_in_simulation": round(self.simulate_share, 3),
        }


class RawMujoco:
    """`mujoco.rollout` of whole sequences: the speed of MuJoCo itself on `threads` threads."""

    def __init__(self, model: mujoco.MjModel, frame_skip: int, threads: int) -> None:
        self.model, self.frame_skip = model, frame_skip
        self.pool = mj_rollout.Rollout(nthread=threads if threads > 1 else 0)
        self.datas = [mujoco.MjData(model) for _ in range(threads)]

    def run(self, state: SimState, actions: np.ndarray) -> int:
        n, horizon, _ = actions.shape
        nstep = horizon * self.frame_skip
        control = np.ascontiguousarray(np.repeat(actions, self.frame_skip, axis=1))
        out = np.empty((n, nstep, state.physics.size))
        sensordata = np.empty((n, nstep, self.model.nsensordata))
        self.pool.rollout(
            [self.model] * n,
            self.datas,
            np.repeat(state.physics[None], n, axis=0),
            control,
            control_spec=mujoco.mjtState.mjSTATE_CTRL.value,
            skip_checks=True,
            nstep=nstep,
            initial_warmstart=np.repeat(state.warmstart[None], n, axis=0),
            state=out,
            sensordata=sensordata,
        )
        return n * horizon

    def close(self) -> None:
        self.pool.close()


def random_sequences(controls: Any, rows: int, rng: np.random.Generator) -> np.ndarray:
    """`rows` random vectors of the planner's parametrisation (`Planner.controls`) as
    actions: per step, Gaussian actions; over knots, interpolated, as smooth as the
    planner's, whose physics costs more per step."""
    span, center = controls.high - controls.low, (controls.high + controls.low) / 2
    params = center + 0.3 * span * rng.standard_normal((rows, controls.dim))
    return controls.actions(np.clip(params, controls.low, controls.high))


def gym_loop(env: gym.Env, state: SimState, actions: np.ndarray) -> int:
    """The original's evaluation: set_state(qpos, qvel) and env.step per individual."""
    unwrapped = env.unwrapped
    qpos = state.record["qpos"]
    qvel = state.record["qvel"]
    steps = 0
    for sequence in actions:
        unwrapped.set_state(qpos, qvel)
        for action in sequence:
            _, _, terminated, _, _ = unwrapped.step(action)
            steps += 1
            if terminated:
                break
    return steps


def run_bench(
    env_id: str,
    threads: int | None = None,
    horizon: int = 20,
    generations: int = 20,
    states: int = 10,
    seed: int = 0,
    backend: str = "auto",
    progress: Callable[[], None] | None = None,
    checkpoint: str | None = None,
    planner_options: dict | None = None,
    env_kwargs: dict | None = None,
) -> BenchResult:
    """Play `states` steps of a real episode, timing at each state one planning cycle, the
    same number of raw-MuJoCo generations, and one Gymnasium-loop generation.

    With `checkpoint`, the planner is p-RHEA with that run's learned prior (generation 1 is
    closed-loop policy rollouts), and the episode is a p-RHEA episode. `planner_options` are
    more `PlannerConfig` fields (the optimiser and its settings, knots); `env_kwargs` those
    of `gymnasium.make`. The episode is set up as `prhea play` sets it up
    (`evaluate.PlannerAgent`)."""
    config = PlannerConfig(horizon=horizon, generations=generations, **(planner_options or {}))
    env_kwargs = dict(env_kwargs or {})  # the same env for the planner and the loop below
    agent = PlannerAgent(
        env_id, config, checkpoint, threads, backend=backend, env_kwargs=env_kwargs
    )
    env, model = agent.env, agent.model
    planner = agent.planner(np.random.default_rng(seed))
    prior = planner.prior
    raw = RawMujoco(model.model, model.frame_skip, model.threads)
    loop_env = gym.make(env_id, **env_kwargs)
    loop_env.reset(seed=seed)
    rng = np.random.default_rng(seed + 1)
    shape = (planner.population_size, horizon, model.action_dim)
    controls = planner.controls

    totals = {"planner": [0, 0.0], "raw": [0, 0.0], "gym": [0, 0.0]}
    simulate_seconds = 0.0
    episode = 0
    env.reset(seed=seed)
    try:
        planner.plan(model.capture(env.unwrapped.data))  # warm-up: first-call allocations
        planner.reset()
        for _ in range(states):
            state = model.capture(env.unwrapped.data)
            t0 = time.perf_counter()
            plan = planner.plan(state)
            totals["planner"][1] += time.perf_counter() - t0
            totals["planner"][0] += plan.sim_steps
            simulate_seconds += plan.sim_seconds
            for _ in range(generations):
                actions = random_sequences(controls, shape[0], rng)
                t0 = time.perf_counter()
                totals["raw"][0] += raw.run(state, actions)
                totals["raw"][1] += time.perf_counter() - t0
            actions = random_sequences(controls, shape[0], rng)
            t0 = time.perf_counter()
            totals["gym"][0] += gym_loop(loop_env, state, actions)
            totals["gym"][1] += time.perf_counter() - t0
            _, _, terminated, truncated, _ = env.step(plan.actions[0])
            planner.advance(1)
            if terminated or truncated:
                episode += 1
                env.reset(seed=seed + episode)
                planner.reset()
            if progress is not None:
                progress()
    finally:
        raw.close()
        agent.close()
        loop_env.close()
    rate = {k: steps / seconds for k, (steps, seconds) in totals.items()}
    return BenchResult(
        env_id=env_id,
        algo="rhea" if prior is None else "prhea",
        threads=model.threads,
        horizon=horizon,
        population_size=shape[0],
        generations=generations,
        states=states,
        planner=rate["planner"],
        raw=rate["raw"],
        gym_loop=rate["gym"],
        simulate_share=simulate_seconds / totals["planner"][1],
        optimizer=config.optimizer,
        knots=config.knots,
        interpolation=config.interpolation if config.knots else None,
        seed=seed,
        backend=model.backend,
    )


@dataclass(frozen=True)
class TrainingBenchResult:
    """A training run's own loop against raw MuJoCo on the states it trains on."""

    env_id: str
    threads: int
    cycles: int
    training: float
    raw: float
    learn_share: float

    def as_dict(self) -> dict:
        return {
            "env": self.env_id,
            "threads": self.threads,
            "cycles": self.cycles,
            "training_steps_per_s": round(self.training, 1),
            "raw_mujoco_steps_per_s": round(self.raw, 1),
            "training_vs_raw": round(self.training / self.raw, 3),
            "learning_share": round(self.learn_share, 3),
        }


TRAINING_FILES = ("config.json", "checkpoint.npz", "progress.csv")


def check_training_run(run_dir: Path, env_id: str) -> None:
    """A `CheckpointError` unless `run_dir` holds a training run of `env_id`."""
    from prhea.checkpoint import CheckpointError

    if not (run_dir / "checkpoint.npz").exists():
        raise CheckpointError(f"no training run to bench at {run_dir} (no checkpoint.npz)")
    try:
        saved = json.loads((run_dir / "config.json").read_text())["config"]["env_id"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise CheckpointError(f"{run_dir} has no readable config.json ({exc})") from None
    if saved != env_id:
        raise CheckpointError(f"{run_dir} is a run of {saved!r}, not {env_id!r}")


def run_training_bench(
    env_id: str,
    run_dir: Path,
    cycles: int = 100,
    threads: int | None = None,
    seed: int = 0,
    progress: Callable[[], None] | None = None,
) -> TrainingBenchResult:
    """Resume a copy of the training run `run_dir` for `cycles` cycles of Algorithm 1
    (planning, the executed steps, learning, progress rows) and, after each cycle, time raw
    MuJoCo on the state the next cycle starts from: as many sequences of random actions as
    a cycle's NG generations of NP x H. The two alternate cycle by cycle, so that machine
    noise hits them alike; the run itself is not touched.

    The first cycle is a warm-up and not timed; checkpoint writes (every 5 minutes in a real
    run, well under 1% of its time) are left out of the copy."""
    from prhea.checkpoint import CheckpointError
    from prhea.train import Trainer

    run_dir = Path(run_dir)
    check_training_run(run_dir, env_id)
    with tempfile.TemporaryDirectory(prefix="prhea-bench-") as folder:
        copy = Path(folder) / "run"
        copy.mkdir()
        for name in TRAINING_FILES:
            if (run_dir / name).exists():
                shutil.copy2(run_dir / name, copy / name)
        config_path = copy / "config.json"
        saved = json.loads(config_path.read_text())
        saved["config"].update(checkpoint_every_cycles=10**9, checkpoint_every_minutes=1e9)
        config_path.write_text(json.dumps(saved))
        try:
            trainer = Trainer.resume(copy, threads, budget=2**62)
        except CheckpointError as exc:  # name the user's run, not this copy of it
            raise CheckpointError(str(exc).replace(str(copy), str(run_dir))) from None
        model, planner = trainer.model, trainer.planner
        raw = RawMujoco(model.model, model.frame_skip, model.threads)
        rng = np.random.default_rng(seed)
        rows = planner.population_size
        totals = {"raw_steps": 0, "raw_s": 0.0, "training_s": 0.0}
        marks: dict[str, Any] = {}

        def after_cycle(counters, rate) -> None:
            now = clock.running()
            if marks:
                totals["training_s"] += now - marks["left"]
            else:  # the end of the warm-up cycle
                marks.update(steps=counters.sim_steps, learn_s=counters.learn_s)
            state = model.capture(trainer.env.unwrapped.data)
            t0 = clock.running()
            for _ in range(planner.config.generations):
                actions = random_sequences(planner.controls, rows, rng)
                totals["raw_steps"] += raw.run(state, actions)
            totals["raw_s"] += clock.running() - t0
            marks["counters"] = counters
            if progress is not None:
                progress()
            marks["left"] = clock.running()

        try:
            trainer.run(progress=after_cycle, stop_after_cycles=cycles + 1)
        finally:
            raw.close()
        counters = marks["counters"]
        steps = counters.sim_steps - marks["steps"]
        return TrainingBenchResult(
            env_id=env_id,
            threads=model.threads,
            cycles=cycles,
            training=steps / totals["training_s"],
            raw=totals["raw_steps"] / totals["raw_s"],
            learn_share=(counters.learn_s - marks["learn_s"]) / totals["training_s"],
        )
