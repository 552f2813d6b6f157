"""Envs outside the 8 native tasks (the env-copy path) resume exactly too."""

import numpy as np
import pytest

from prhea.sim import ForwardModel, make_forward_model
from prhea.sim.envcopy import EnvCopyModel
from prhea.train import TrainConfig, Trainer
from tests.conftest import reachable_env
from tests.test_train import progress_rows

REACHER = dict(
    env_id="Reacher-v5",
    budget=2_500,
    horizon=4,
    generations=2,
    replay_start=12,
    buffer_size=200,
    batch_size=8,
    updates_per_cycle=2,
    max_episode_steps=14,  # Reacher never terminates: episodes end here, and the env resets
    checkpoint_every_cycles=4,
)


def env_copy(env_id, seed, steps):
    env = reachable_env(env_id, seed=seed, steps=steps)
    return env, make_forward_model(env, threads=1, backend="env-copy")


def step_after(env_id, arrays, action):
    """One step of a fresh env (in some other state) after restoring `arrays`."""
    other, model = env_copy(env_id, seed=5, steps=3)
    model.restore(other.unwrapped.data, model.state_from_arrays(arrays))
    return other, other.unwrapped.step(action)


# Reacher-v5 is no native task; Ant-v5 through the env-copy path reads a quantity that MuJoCo
# derived in the step before (the torso's position, xpos) before it simulates.
@pytest.mark.parametrize("env_id", ["Reacher-v5", "Ant-v5"])
def test_a_state_round_trips_through_arrays_and_steps_the_same(env_id):
    env, model = env_copy(env_id, seed=0, steps=7)
    assert isinstance(model, EnvCopyModel)
    arrays = model.state_arrays(model.capture(env.unwrapped.data))
    assert "data/xpos" in arrays
    action = np.linspace(-0.7, 0.5, model.action_dim)
    expected = env.unwrapped.step(action)
    restored, got = step_after(env_id, arrays, action)
    np.testing.assert_array_equal(got[0], expected[0])
    assert got[1:3] == expected[1:3]
    for name in ("qpos", "qvel", "xpos", "qacc_warmstart"):
        np.testing.assert_array_equal(
            getattr(restored.unwrapped.data, name), getattr(env.unwrapped.data, name)
        )


def test_the_full_physics_state_alone_would_not_do():
    """The test above has teeth: without the derived quantities Ant's reward changes."""
    env, model = env_copy("Ant-v5", seed=0, steps=7)
    arrays = model.state_arrays(model.capture(env.unwrapped.data))
    physics_only = {k: v for k, v in arrays.items() if not k.startswith("data/")}
    other, _ = env_copy("Ant-v5", seed=5, steps=3)
    ForwardModel.restore(
        model, other.unwrapped.data, ForwardModel.state_from_arrays(model, physics_only)
    )
    action = np.linspace(-0.7, 0.5, model.action_dim)
    assert other.unwrapped.step(action)[1] != env.unwrapped.step(action)[1]


def test_reacher_training_resumes_exactly(tmp_path):
    config = TrainConfig(**REACHER)
    straight = Trainer.create(config, tmp_path / "straight", threads=1)
    assert isinstance(straight.model, EnvCopyModel)
    straight.run()
    interrupted = Trainer.create(config, tmp_path / "stopped", threads=1)
    interrupted.run(stop_after_cycles=11)  # mid-episode, past replay start
    assert interrupted.counters.episode_length > 0 and interrupted.counters.updates > 0
    resumed = Trainer.resume(tmp_path / "stopped", threads=1)
    resumed.run()
    assert resumed.counters.sim_steps == straight.counters.sim_steps
    assert resumed.counters.episodes == straight.counters.episodes >= 2
    for name, value in straight.params.items():
        np.testing.assert_array_equal(np.asarray(resumed.params[name]), np.asarray(value))
    assert progress_rows(tmp_path / "stopped") == progress_rows(tmp_path / "straight")
