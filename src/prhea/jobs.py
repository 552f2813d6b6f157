"""Job kinds: how a grid's job of each algorithm trains and what then plays its episodes.

A kind has `train(job, folder, threads)` (nothing for RHEA; Algorithm 1 for p-RHEA; PPO's
1M env steps for PPO), which raises `JobInterruptedError` when a stop signal cut it short,
and `agent(job, folder, threads)`, which gives an object whose `play(seed, max_steps,
rng_seed)` plays one evaluation episode (`evaluate.PlannerAgent`, `ppo.PPOAgent`).
`experiment.run_job` dispatches to `KINDS[job.algo.kind]`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Protocol

from prhea import grid
from prhea.grid import Job


class JobInterruptedError(RuntimeError):
    """A job's training was stopped (signal) before its budget; a rerun resumes it."""


class JobKind(Protocol):
    def train(self, job: Job, folder: Path, threads: int) -> None: ...

    def agent(self, job: Job, folder: Path, threads: int) -> Any: ...


class RHEAKind:
    """Plain RHEA: no training, CMA-ES (or the grid's optimiser) alone plays."""

    def train(self, job: Job, folder: Path, threads: int) -> None:
        return None

    def agent(self, job: Job, folder: Path, threads: int):
        from prhea.evaluate import PlannerAgent

        return PlannerAgent(
            job.task, job.planner_config(), None, threads, env_kwargs=job.env_kwargs
        )


class PRHEAKind:
    """p-RHEA: Algorithm 1 in `folder/train` (resumed where it stopped), then the planner
    plays with the trained prior. Training uses the algorithm's `planner` settings (its
    optimiser and parametrisation) and then its `train` settings; H and NG are the paper's
    training ones (20, 5) unless `train` sets them."""

    def train(self, job: Job, folder: Path, threads: int) -> None:
        from prhea.train import TrainConfig, Trainer

        run_dir = folder / "train"
        if (run_dir / "checkpoint.npz").exists():
            # a grid given another budget for the job goes on (or stops) at that one
            trainer = Trainer.resume(run_dir, threads, budget=job.budget)
        else:
            config = TrainConfig(
                env_id=job.task,
                seed=job.seed,
                budget=job.budget,
                env_kwargs=job.env_kwargs,
                **job.algo.train_settings(),
            )
            trainer = Trainer.create(config, run_dir, threads)
        counters = trainer.run()
        if counters.sim_steps < trainer.config.total_budget:
            raise JobInterruptedError(f"{job.key}: training stopped; rerun to resume it")

    def agent(self, job: Job, folder: Path, threads: int):
        from prhea.evaluate import PlannerAgent

        return PlannerAgent(
            job.task, job.planner_config(), folder / "train", threads, env_kwargs=job.env_kwargs
        )


class PPOKind:
    """PPO (Stable-Baselines3, the Zoo's hyperparameters) trained for the job's budget of
    env steps in `folder/train`, then its deterministic policy plays."""

    def train(self, job: Job, folder: Path, threads: int) -> None:
        from prhea.ppo import FILENAME, train_ppo

        run_dir = folder / "train"
        if (run_dir / FILENAME).exists():
            return
        # one PyTorch thread whatever `threads` is (`prhea.ppo.PPO_THREADS`)
        if not train_ppo(job.task, job.seed, job.budget, run_dir, env_kwargs=job.env_kwargs):
            raise JobInterruptedError(f"{job.key}: training stopped; rerun to resume it")

    def agent(self, job: Job, folder: Path, threads: int):
        from prhea.ppo import PPOAgent

        return PPOAgent(job.task, folder / "train", env_kwargs=job.env_kwargs)


KINDS: dict[str, JobKind] = {"rhea": RHEAKind(), "prhea": PRHEAKind(), "ppo": PPOKind()}
assert tuple(KINDS) == grid.KINDS  # the names a grid file may give, one kind each
