"""Training: save/load round trips, resume equals uninterrupted, bad checkpoints, the CLI."""

import csv
import io
import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from prhea import checkpoint
from prhea.optim import OPTIMIZERS
from prhea.train import PROGRESS_COLUMNS, TrainConfig, Trainer, learning_start, n_step_returns

TINY = dict(
    env_id="InvertedPendulum-v5",
    budget=25_000,
    replay_start=100,
    buffer_size=500,
    updates_per_cycle=5,
    checkpoint_every_cycles=4,
)


def run_cli(*args, timeout=600):
    return subprocess.run(
        [sys.executable, "-m", "prhea.cli", *args], capture_output=True, text=True, timeout=timeout
    )


def progress_rows(run_dir):
    # every row ends as the header does: a resume rewrites the rows it keeps with "\n", so
    # an appended "\r\n" (the csv module's default) made a resumed file differ in bytes
    raw = (run_dir / "progress.csv").read_bytes()
    assert b"\r" not in raw
    lines = raw.decode().splitlines()
    assert lines[0] == ",".join(PROGRESS_COLUMNS)
    timing = {PROGRESS_COLUMNS.index(c) for c in ("wall_s", "sim_steps_per_s", "learn_s")}
    return [[v for i, v in enumerate(r.split(",")) if i not in timing] for r in lines[1:]]


OPTIMIZER_SETTINGS = [{"optimizer": name} for name in OPTIMIZERS] + [
    {"optimizer": "icem", "knots": 4, "interpolation": "cubic"},
    {"optimizer": "cmaes", "value_target_tau": 0.1},  # the lagged value is checkpointed
    {"optimizer": "cmaes", "value_target_steps": 7},  # and the steps waiting for targets
]


@pytest.mark.parametrize(
    "settings",
    OPTIMIZER_SETTINGS,
    ids=[
        "-".join(f"{k}={v}" if k != "optimizer" else v for k, v in s.items())
        for s in OPTIMIZER_SETTINGS
    ],
)
def test_resume_equals_uninterrupted(tmp_path, settings):
    config = TrainConfig(**TINY, **settings)
    straight = Trainer.create(config, tmp_path / "straight", threads=2)
    straight.run()
    interrupted = Trainer.create(config, tmp_path / "stopped", threads=2)
    interrupted.run(stop_after_cycles=9)  # stops mid-episode
    assert interrupted.counters.sim_steps < config.total_budget
    if config.value_target_steps is not None:  # steps waiting for their targets
        assert len(interrupted.pending.rewards) > 0
    resumed = Trainer.resume(tmp_path / "stopped", threads=1)
    resumed.run()
    assert resumed.counters.sim_steps == straight.counters.sim_steps
    for name, value in straight.params.items():
        np.testing.assert_array_equal(np.asarray(resumed.params[name]), np.asarray(value))
    assert progress_rows(tmp_path / "stopped") == progress_rows(tmp_path / "straight")
    assert (tmp_path / "straight" / "curve.png").stat().st_size > 0
    assert list((tmp_path / "straight" / "tb").glob("events.out.tfevents.*"))


def test_a_new_run_starts_from_the_seeds_weights_and_a_resume_draws_none(tmp_path, monkeypatch):
    import jax

    from prhea import nets

    config = TrainConfig(**TINY)
    trainer = Trainer.create(config, tmp_path / "run", threads=1)
    drawn = nets.init_params(jax.random.key(config.seed), trainer.obs_dim, trainer.action_dim)
    for name, value in drawn.items():
        np.testing.assert_array_equal(trainer.params[name], np.asarray(value), err_msg=name)
    trainer.run(stop_after_cycles=2)
    saved = {k: v.copy() for k, v in trainer.params.items()}
    trainer.close()

    def no_draw(*args):
        raise AssertionError("a resume drew initial weights")

    monkeypatch.setattr(nets, "init_params", no_draw)  # the checkpoint's replace them
    resumed = Trainer.resume(tmp_path / "run", threads=1)
    for name, value in saved.items():
        np.testing.assert_array_equal(resumed.params[name], value, err_msg=name)
    resumed.close()


def test_curve_marks_where_learning_starts(tmp_path):
    # the end of the last episode before the buffer held replay_start samples (the first
    # episode of this run lasts 144 steps)
    config = TrainConfig(**{**TINY, "replay_start": 150})
    trainer = Trainer.create(config, tmp_path / "run", threads=1)
    trainer.run()
    trainer.close()
    rows = list(csv.DictReader((tmp_path / "run" / "progress.csv").open()))
    first = next(i for i, r in enumerate(rows) if r["policy_loss"] != "nan")
    assert first > 0  # the test's run has episodes before learning
    assert int(rows[first - 1]["executed_steps"]) < config.replay_start
    assert int(rows[first]["executed_steps"]) >= config.replay_start
    assert learning_start(rows) == float(rows[first - 1]["sim_steps"])
    assert learning_start(rows[:first]) is None


def test_a_resume_on_a_machine_whose_arithmetic_differs_warns(tmp_path, monkeypatch):
    # OpenBLAS picks its kernels per CPU (AVX-512 and AVX2 ones round differently), so a run
    # moved to another CPU goes on, but not bit for bit as it would have where it started
    trainer = Trainer.create(TrainConfig(**TINY), tmp_path / "run", threads=1)
    trainer.run(stop_after_cycles=2)
    trainer.close()
    header, _ = checkpoint.load(tmp_path / "run")
    assert header["numerics"] == checkpoint.numerics()
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the same machine: no warning
        Trainer.resume(tmp_path / "run", threads=1).close()
    elsewhere = {**checkpoint.numerics(), "blas": ["openblas Elsewhere"]}  # not this CPU
    monkeypatch.setattr(checkpoint, "numerics", lambda: elsewhere)
    trainer = Trainer.create(TrainConfig(**TINY), tmp_path / "moved", threads=1)
    trainer.run(stop_after_cycles=2)
    trainer.close()
    monkeypatch.undo()
    with pytest.warns(UserWarning, match="arithmetic differs .blas openblas Elsewhere there"):
        Trainer.resume(tmp_path / "moved", threads=1).close()


def test_a_lagged_value_target_bootstraps_the_targets_from_its_own_network(tmp_path):
    from prhea.nets import NumpyNets

    config = TrainConfig(**{**TINY, "env_id": "Hopper-v5"}, value_target_tau=0.25)
    trainer = Trainer.create(config, tmp_path / "run", threads=1)
    try:
        plan = None
        for _ in range(60):  # past replay start (V(s_L) in the fitness), to a plan that
            trainer._cycle()  # does not end in a fall, so that both targets bootstrap
            if trainer.prior.value_active():
                plan = trainer.planner.plan(trainer.model.capture(trainer.env.unwrapped.data))
                if not plan.terminated:
                    break
        assert plan is not None and not plan.terminated and trainer.counters.updates > 0
        targets = trainer._value_targets(plan)
        # the same rewards, another bootstrap: R_t - R'_t = gamma^(L-t) (V(s_L) - V'(s_L))
        learned = NumpyNets(trainer.params).value(plan.final_obs[None])[0]
        lagged = NumpyNets({**trainer.params, **trainer.target_value}).value(plan.final_obs[None])
        assert learned != lagged[0]
        powers = config.gamma ** (plan.length - np.arange(plan.length))
        np.testing.assert_allclose(plan.returns - targets, powers * (learned - lagged[0]))
        # after a learning cycle the lagged copy moves a quarter of the way to the learned one
        before = {k: v.copy() for k, v in trainer.target_value.items()}
        trainer._learn()
        for name, old in before.items():
            new = np.asarray(trainer.params[name], dtype=np.float64)
            np.testing.assert_allclose(trainer.target_value[name], old + 0.25 * (new - old))
    finally:
        trainer.close()


def test_n_step_returns_cut_their_window_at_the_episodes_end():
    rewards = np.array([1.0, 2.0, 3.0, 4.0])
    tail = np.array([10.0, 20.0, 30.0, 40.0])
    # window 2, gamma 0.5, scale 0.1: R_i = 0.1 (r_i + 0.5 r_{i+1}) + 0.25 tail_i, and the
    # last one sees a single reward before the end
    got = n_step_returns(rewards, 4, 2, tail, 0.5, 0.1)
    want = [0.1 * (1 + 1) + 2.5, 0.1 * (2 + 1.5) + 5.0, 0.1 * (3 + 2) + 7.5, 0.1 * 4 + 20.0]
    np.testing.assert_allclose(got, want)
    np.testing.assert_allclose(n_step_returns(rewards, 1, 10, np.zeros(1), 1.0, 1.0), [10.0])


def test_n_step_targets_are_the_executed_rewards_until_the_value_plans(tmp_path):
    # Hopper falls within a few dozen steps with fresh networks: the first episode's samples
    # enter the buffer at its end, each with the discounted sum of the rewards the env paid
    # over the next N steps, cut at the fall (the value is not in use yet: no bootstrap)
    config = TrainConfig(
        **{**TINY, "env_id": "Hopper-v5", "replay_start": 500}, value_target_steps=6
    )
    trainer = Trainer.create(config, tmp_path / "run", threads=1)
    paid = []
    step = trainer.env.step

    def recording_step(action):
        out = step(action)
        paid.append(out[1])
        return out

    trainer.env.step = recording_step
    try:
        while trainer.counters.episodes == 0:
            trainer._cycle()
            if trainer.counters.episodes == 0:  # the last N - 1 steps wait for their window
                assert len(trainer.buffer) == max(0, len(paid) - 5)
                assert len(trainer.pending.rewards) == len(paid) - len(trainer.buffer)
        assert len(trainer.buffer) == len(paid) and len(trainer.pending.rewards) == 0
        rewards = np.array(paid)
        want = [
            0.1 * sum(config.gamma**k * r for k, r in enumerate(rewards[i : i + 6]))
            for i in range(len(rewards))
        ]
        np.testing.assert_allclose(trainer.buffer.returns[: len(paid)], want, rtol=1e-6)
    finally:
        trainer.close()


def test_n_step_targets_bootstrap_from_the_value_of_the_state_reached(tmp_path):
    config = TrainConfig(**{**TINY, "replay_start": 0}, value_target_steps=3)
    trainer = Trainer.create(config, tmp_path / "run", threads=1)
    try:
        rng = np.random.default_rng(0)
        obs, actions = rng.normal(size=(5, trainer.obs_dim)), rng.normal(size=(5, 1))
        rewards, next_obs = rng.normal(size=5), rng.normal(size=trainer.obs_dim)
        trainer.pending = trainer.pending.extend(obs, actions, rewards)
        trainer._store_n_step(next_obs, None)  # windows of 3 done for steps 0, 1 and 2
        assert len(trainer.buffer) == 3 and len(trainer.pending.rewards) == 2
        states = np.concatenate([obs, next_obs[None]])[[3, 4, 5]]
        values = trainer.prior.nets.value(states)
        g = config.gamma
        want = [
            0.1 * (rewards[i] + g * rewards[i + 1] + g**2 * rewards[i + 2]) + g**3 * values[i]
            for i in range(3)
        ]
        np.testing.assert_allclose(trainer.buffer.returns[:3], want, rtol=1e-6)
        # at a terminal state the two steps left get no bootstrap for the windows it cuts
        trainer._store_n_step(next_obs, "terminated")
        r3, r4 = rewards[3], rewards[4]
        np.testing.assert_allclose(
            trainer.buffer.returns[3:5], [0.1 * (r3 + g * r4), 0.1 * r4], rtol=1e-6
        )
        assert len(trainer.pending.rewards) == 0
        # an episode of 5 steps at once: a terminal cuts only the windows that reach it, a
        # time limit bootstraps them from the last state
        for end, last in (
            ("terminated", 0.0),
            ("truncated", trainer.prior.nets.value(next_obs[None])[0]),
        ):
            trainer.buffer = type(trainer.buffer)(50, trainer.obs_dim, 1)
            trainer.pending = trainer.pending.extend(obs, actions, rewards)
            trainer._store_n_step(next_obs, end)
            tail = np.concatenate([values[:2], [last, last, last]])
            window = [(0, 3), (1, 3), (2, 3), (3, 2), (4, 1)]
            want = [
                0.1 * sum(g**k * rewards[i + k] for k in range(m)) + g**m * tail[i]
                for i, m in window
            ]
            np.testing.assert_allclose(trainer.buffer.returns[:5], want, rtol=1e-6, err_msg=end)
            np.testing.assert_allclose(trainer.buffer.obs[:5], obs, rtol=1e-6)
    finally:
        trainer.close()


def test_training_episodes_end_at_the_envs_own_time_limit(tmp_path):
    # a task made with a 30-step TimeLimit (a user's own env, say) trains 30-step episodes,
    # not the paper's 1000; an explicit max_episode_steps still wins
    def lengths(run_dir):
        rows = csv.DictReader(io.StringIO((run_dir / "progress.csv").read_text()))
        return [int(row["length"]) for row in rows]

    config = TrainConfig(**{**TINY, "budget": 12_000, "env_kwargs": {"max_episode_steps": 30}})
    Trainer.create(config, tmp_path / "own", threads=1).run()
    assert lengths(tmp_path / "own") and max(lengths(tmp_path / "own")) == 30
    capped = TrainConfig(**{**TINY, "budget": 12_000, "max_episode_steps": 20})
    Trainer.create(capped, tmp_path / "capped", threads=1).run()
    assert lengths(tmp_path / "capped") and max(lengths(tmp_path / "capped")) == 20


def test_checkpoint_round_trips_bit_for_bit(tmp_path):
    trainer = Trainer.create(TrainConfig(**TINY), tmp_path / "run", threads=1)
    trainer.run(stop_after_cycles=12)
    header, arrays = checkpoint.load(tmp_path / "run")
    assert header["kind"] == "training" and header["env_id"] == "InvertedPendulum-v5"
    checkpoint.save(tmp_path / "copy.npz", header, arrays)
    header2, arrays2 = checkpoint.load(tmp_path / "copy.npz")
    assert set(arrays2) == set(arrays)
    for name in arrays:
        np.testing.assert_array_equal(arrays2[name], arrays[name])
        assert arrays2[name].dtype == arrays[name].dtype
    assert header2["counters"] == header["counters"] and header2["rng"] == header["rng"]
    resumed = Trainer.resume(tmp_path / "run", threads=1)
    for name, value in trainer.params.items():
        np.testing.assert_array_equal(np.asarray(resumed.params[name]), np.asarray(value))
    assert len(resumed.buffer) == len(trainer.buffer)


def test_bad_checkpoints_are_rejected(tmp_path):
    trainer = Trainer.create(TrainConfig(**TINY), tmp_path / "run", threads=1)
    trainer.run(stop_after_cycles=2)
    good = (tmp_path / "run" / "checkpoint.npz").read_bytes()
    cases = {
        "truncated.npz": good[: len(good) // 2],
        "corrupt.npz": good[:1000] + bytes(b ^ 0xFF for b in good[1000:1400]) + good[1400:],
        "garbage.npz": b"not a checkpoint at all",
    }
    said = {"garbage.npz": "is not an .npz archive: not a prhea checkpoint"}  # not "pickled"
    for name, payload in cases.items():
        (tmp_path / name).write_bytes(payload)
        with pytest.raises(checkpoint.CheckpointError, match=said.get(name)):
            checkpoint.load_params(tmp_path / name, "InvertedPendulum-v5", 4, 1)
    with pytest.raises(checkpoint.CheckpointError, match="not 'Hopper-v5'"):
        checkpoint.load_params(tmp_path / "run", "Hopper-v5", 11, 3)
    # the CLI says so in one line, exit 2
    for name in [*cases, "run"]:
        result = run_cli(
            "play", "Hopper-v5", "--algo", "prhea", "--checkpoint", str(tmp_path / name),
            "--max-steps", "2",
        )  # fmt: skip
        assert result.returncode == 2, result.stderr
        assert len(result.stderr.strip().splitlines()) == 1, result.stderr
        assert "Traceback" not in result.stderr


def test_cli_train_then_play_with_the_learned_prior(tmp_path):
    run = tmp_path / "run"
    result = run_cli(
        "train", "InvertedPendulum-v5", "--budget", "15000", "--replay-start", "100",
        "--buffer-size", "500", "--updates-per-cycle", "5", "--out", str(run), "--no-progress",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    config = json.loads((run / "config.json").read_text())["config"]
    assert config["budget"] == 15000 and config["generations"] == 5
    result = run_cli(
        "play", "InvertedPendulum-v5", "--algo", "prhea", "--checkpoint", str(run),
        "--max-steps", "20", "--json",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert report["algo"] == "prhea" and report["generations"] == 5
    assert report["episodes"][0]["length"] >= 1
    # resuming a finished run with a larger budget continues it
    result = run_cli("train", "--resume", str(run), "--budget", "20000", "--no-progress")
    assert result.returncode == 0, result.stderr
    header, _ = checkpoint.load(run)
    assert header["counters"]["sim_steps"] >= 20000


def test_sigterm_checkpoints_and_exits_130(tmp_path):
    # not 0: `prhea train ... && prhea play ...` must not go on with an unfinished run
    run = tmp_path / "run"
    process = subprocess.Popen(
        [sys.executable, "-m", "prhea.cli", "train", "InvertedPendulum-v5", "--budget",
         "5000000", "--out", str(run), "--no-progress", "--checkpoint-every", "100000"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    deadline = time.time() + 120
    while not (run / "progress.csv").exists() and time.time() < deadline:
        time.sleep(0.2)
    time.sleep(3)
    process.send_signal(signal.SIGTERM)
    _, stderr = process.communicate(timeout=120)
    assert process.returncode == 130, stderr
    assert "stopped; resume with --resume" in stderr
    header, _ = checkpoint.load(run)
    assert 0 < header["counters"]["sim_steps"] < 5_000_000


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["train", "Nope-v5"], "unknown environment"),
        (["train"], "ENV_ID"),
        (["train", "Hopper-v5", "--budget", "0"], "--budget"),
        (["train", "Hopper-v5", "--value-target-tau", "0"], "--value-target-tau"),
        (["train", "Hopper-v5", "--value-target-tau", "1.5"], "--value-target-tau"),
        (["train", "Hopper-v5", "--value-target-steps", "0"], "--value-target-steps"),
        # each of the 50 updates a cycle would cost more than the whole buffer
        (["train", "Hopper-v5", "--batch-size", "30000"], "must be at most the buffer size"),
        (["train", "--resume", "/nonexistent/run"], "config.json"),
        (["train", "Hopper-v5", "--out", "/proc/no/such/run", "--budget", "100"], "/proc/no"),
        (["play", "Hopper-v5", "--algo", "prhea"], "--checkpoint"),
    ],
)
def test_train_bad_input(args, needle):
    result = run_cli(*args)
    assert result.returncode == 2
    assert len(result.stderr.strip().splitlines()) == 1, result.stderr
    assert needle in result.stderr


def test_the_documented_recipe_imports_foreign_weights(tmp_path):
    """docs/checkpoint-format.md's code writes a checkpoint that prhea loads and plays."""
    from pathlib import Path

    doc = (Path(__file__).parents[1] / "docs" / "checkpoint-format.md").read_text()
    code = doc.split("```python\n", 1)[1].split("```", 1)[0]
    namespace = {}
    exec(code, namespace)
    rng = np.random.default_rng(0)
    shapes = [(4, 128), (128,), (128, 128), (128,), (128, 1), (1,)]
    policy = [rng.standard_normal(s) * 0.1 for s in shapes]
    value = [rng.standard_normal(s) * 0.1 for s in shapes]
    path = tmp_path / "imported.npz"
    namespace["write_weights"](path, "InvertedPendulum-v5", policy, value, [-0.5])
    params = checkpoint.load_params(path, "InvertedPendulum-v5", 4, 1)
    np.testing.assert_array_equal(params["policy/w2"], policy[2].astype(np.float32))
    result = run_cli(
        "play", "InvertedPendulum-v5", "--algo", "prhea", "--checkpoint", str(path),
        "--max-steps", "5", "--json",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr


def test_resume_rejects_a_bad_config_and_a_closed_model_refuses_to_run(tmp_path):
    trainer = Trainer.create(TrainConfig(**TINY), tmp_path / "run", threads=1)
    trainer.run(stop_after_cycles=1)
    with pytest.raises(RuntimeError, match="closed"):
        trainer.model.simulate(
            trainer.model.capture(trainer.env.unwrapped.data), np.zeros((1, 2, 1))
        )
    config = json.loads((tmp_path / "run" / "config.json").read_text())
    config["config"]["horizon"] = 0
    (tmp_path / "run" / "config.json").write_text(json.dumps(config))
    with pytest.raises(
        checkpoint.CheckpointError, match=r"checkpoint recorded \(horizon 20 -> 0\)"
    ):
        Trainer.resume(tmp_path / "run")


def test_a_training_run_is_benched_on_a_copy_of_itself(tmp_path):
    from prhea.bench import run_training_bench

    config = TrainConfig(**{**TINY, "budget": 4_000})
    Trainer.create(config, tmp_path / "run", threads=1).run()
    files = {p.name: p.read_bytes() for p in (tmp_path / "run").iterdir() if p.is_file()}
    ticks = []
    run = tmp_path / "run"
    result = run_training_bench("InvertedPendulum-v5", run, 3, 1, progress=lambda: ticks.append(1))
    assert len(ticks) == 4  # a warm-up cycle, then the 3 timed ones
    assert result.training > 0 and result.raw > 0 and 0 < result.learn_share < 1
    assert result.as_dict()["training_vs_raw"] == round(result.training / result.raw, 3)
    # the run itself is left as it was: it trains on from where it stopped
    assert {p.name: p.read_bytes() for p in (tmp_path / "run").iterdir() if p.is_file()} == files
    with pytest.raises(checkpoint.CheckpointError, match="is a run of 'InvertedPendulum-v5'"):
        run_training_bench("Hopper-v5", tmp_path / "run", cycles=2)
