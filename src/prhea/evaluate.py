"""Evaluation episodes: the one place where an episode of a planner is set up and played.

`PlannerAgent` holds what RHEA and p-RHEA need in the real env (the env, its forward
model, the planner's settings and the prior's weights) and plays episodes: `prhea play`,
`prhea bench` and the grid's jobs all use it. `play_resumable` plays an evaluation
episode that survives interruption: every `PARTIAL_EVERY_S` it saves the episode so far
(actions, rewards, the planner's warm start and generator), and a rerun replays those
actions in the env and goes on from there, to the same result as an uninterrupted episode.
An RHEA H=50 episode of Humanoid takes hours.
"""

from __future__ import annotations

import dataclasses
import io
import json
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from prhea.config import PlannerConfig
from prhea.files import atomic_write_bytes
from prhea.planner import Planner
from prhea.play import Episode, PartialEpisode, StepCallback, episode_limit, play_episode
from prhea.prior import LearnedPrior
from prhea.sim import make_env, make_forward_model

PARTIAL_EVERY_S = 60.0  # how often a long evaluation episode saves itself


class PlannerAgent:
    """RHEA (no `checkpoint`) or p-RHEA (the weights of a run, a checkpoint file, or
    "pretrained") on `gymnasium.make(env_id, **env_kwargs)`, with `config`'s planner;
    `render` records frames. `env_kwargs` None: p-RHEA plays in the env its networks were
    trained in (the keyword arguments its checkpoint records), RHEA in the default env."""

    def __init__(
        self,
        env_id: str,
        config: PlannerConfig,
        checkpoint: Path | str | None = None,
        threads: int | None = None,
        render: bool = False,
        backend: str = "auto",
        env_kwargs: dict | None = None,
    ) -> None:
        from prhea.checkpoint import check_task, load_for, params_from, trained_env_kwargs

        # read once: the env keyword arguments the networks were trained with, which None
        # plays in, are needed before the env is made, the weights after
        saved = load_for(checkpoint, env_id) if checkpoint is not None else None
        self.trained_env_kwargs = trained_env_kwargs(saved[0]) if saved else {}
        self.trained_header: dict = saved[0] if saved else {}
        """The checkpoint's header (empty for RHEA): its run's config and counters."""
        self.trained_numerics: dict | None = saved[0].get("numerics") if saved else None
        """`checkpoint.numerics()` of the machine the networks were saved on (None: RHEA, or
        a checkpoint from before it was recorded)."""
        if env_kwargs is None:
            env_kwargs = self.trained_env_kwargs
        self.env_id, self.config = env_id, config
        self.env_kwargs = dict(env_kwargs or {})
        render_mode = {"render_mode": "rgb_array"} if render else {}
        self.env = make_env(env_id, **self.env_kwargs, **render_mode)
        try:
            self.model = make_forward_model(self.env, threads, backend)
        except BaseException:
            self.env.close()
            raise
        self.params = None
        try:
            if saved is not None:
                header, arrays = saved
                check_task(header, env_id, self.model.obs_dim, self.model.action_dim)
                self.params = params_from(arrays, self.model.obs_dim, self.model.action_dim)
            # the planner refuses settings that would not fit in memory, before any work
            self.population_size = self.planner(np.random.default_rng(0)).population_size
        except BaseException:
            self.close()
            raise

    @property
    def algo(self) -> str:
        return "rhea" if self.params is None else "prhea"

    @property
    def episode_limit(self) -> int:
        return episode_limit(self.env)

    def planner(self, rng: np.random.Generator) -> Planner:
        """A planner drawing from `rng`, with the prior (drawing from it too) for p-RHEA."""
        prior = LearnedPrior(self.params, rng) if self.params is not None else None
        return Planner(self.model, self.config, rng, prior)

    def play(
        self,
        seed: int,
        max_steps: int | None = None,
        rng_seed: int | None = None,
        on_step: StepCallback | None = None,
        on_frame: Callable[[], None] | None = None,
    ) -> Episode:
        """One episode from `env.reset(seed=seed)`; the planner draws from a generator
        seeded with `rng_seed` (default `seed`)."""
        rng = np.random.default_rng(seed if rng_seed is None else rng_seed)
        return play_episode(
            self.env,
            self.planner(rng),
            seed,
            max_steps or self.episode_limit,
            on_step,
            on_frame=on_frame,
        )

    def play_resumable(
        self,
        partial_path: Path,
        seed: int,
        max_steps: int | None = None,
        rng_seed: int | None = None,
        on_step: StepCallback | None = None,
        every_s: float = PARTIAL_EVERY_S,
    ) -> Episode:
        """`play`, saving the episode so far to `partial_path` every `every_s` seconds and
        continuing from it where it exists (the file is removed once the episode is over)."""
        rng = np.random.default_rng(seed if rng_seed is None else rng_seed)
        setup = self.setup()
        start = load_partial(partial_path, seed, rng, setup) if partial_path.exists() else None
        last = [time.perf_counter()]

        def on_partial(partial: PartialEpisode) -> None:
            if time.perf_counter() - last[0] >= every_s:
                save_partial(partial_path, partial, rng, setup)
                last[0] = time.perf_counter()

        episode = play_episode(
            self.env,
            self.planner(rng),
            seed,
            max_steps or self.episode_limit,
            on_step,
            start=start,
            on_partial=on_partial,
        )
        partial_path.unlink(missing_ok=True)
        return episode

    def setup(self) -> dict:
        """What an episode of this agent depends on besides its seed, as JSON: a partial
        episode saved under other settings is not continued."""
        return {
            "env_id": self.env_id,
            "env_kwargs": self.env_kwargs,
            "algo": self.algo,
            "planner": dataclasses.asdict(self.config),
        }

    def close(self) -> None:
        self.model.close()
        self.env.close()

    def __enter__(self) -> PlannerAgent:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def save_partial(
    path: Path, partial: PartialEpisode, rng: np.random.Generator, setup: dict | None = None
) -> None:
    """An episode part way, with the generator's state at that point and the agent's
    `setup` (npz + JSON, no pickle), written atomically."""
    from prhea.checkpoint import rng_state

    header = {
        "seed": partial.seed,
        "sim_steps": partial.sim_steps,
        "wall_s": partial.wall_s,
        "rng": rng_state(rng),
        "setup": setup or {},
    }
    arrays = {"actions": partial.actions, "rewards": partial.rewards}
    arrays.update({f"planner/{k}": v for k, v in partial.planner_state.items()})
    buffer = io.BytesIO()
    np.savez(buffer, header=np.frombuffer(json.dumps(header).encode(), np.uint8), **arrays)
    atomic_write_bytes(path, buffer.getvalue())


def load_partial(
    path: Path, seed: int, rng: np.random.Generator, setup: dict | None = None
) -> PartialEpisode:
    """The episode saved at `path`, which must be of `seed` and `setup`; sets `rng` to its
    saved state."""
    from prhea.checkpoint import CheckpointError, restore_rng

    try:
        with np.load(path, allow_pickle=False) as f:
            header = json.loads(f["header"].tobytes())
            arrays = {k: f[k] for k in f.files if k != "header"}
        saved_rng = restore_rng(header["rng"])
        actions, rewards = arrays["actions"], arrays["rewards"]
    except (OSError, ValueError, KeyError) as exc:
        raise CheckpointError(f"partial episode {path} is unreadable ({exc}); delete it") from None
    if header["seed"] != seed:
        raise CheckpointError(f"partial episode {path} is of seed {header['seed']}, not {seed}")
    # a file from before partial episodes recorded their setup is taken as it is, and one
    # from before a planner field existed was played with that field's default
    saved_setup = header.get("setup", json.loads(json.dumps(setup)))
    if isinstance(saved_setup, dict) and isinstance(saved_setup.get("planner"), dict):
        defaults = json.loads(json.dumps(dataclasses.asdict(PlannerConfig())))
        saved_setup["planner"] = {**defaults, **saved_setup["planner"]}
    if setup is not None and saved_setup != json.loads(json.dumps(setup)):
        raise CheckpointError(
            f"partial episode {path} was played with other settings; delete it to replay it"
        )
    rng.bit_generator.state = saved_rng.bit_generator.state
    return PartialEpisode(
        seed=seed,
        actions=actions,
        rewards=rewards,
        sim_steps=int(header["sim_steps"]),
        wall_s=float(header["wall_s"]),
        planner_state={  # (files from before the optimisers' carry hold warm_start and best)
            k.removeprefix("planner/"): v
            for k, v in arrays.items()
            if k.startswith("planner/") or k in ("warm_start", "best")
        },
    )
