"""Which PPO library serves prhea's PPO2 column better: Stable-Baselines3 (PyTorch) or SBX
(its JAX port). Trains PPO with RL Baselines3 Zoo's published Hopper hyperparameters for
`--steps` env steps on one core and prints env steps per second. Training runs whole rollouts
of 512 env steps, so the steps timed (and reported) are `--steps` rounded up to a multiple of
512.

Run once per library, each in a venv that has it:
    python benchmarks/ppo_library.py --lib sb3 --steps 20000
    python benchmarks/ppo_library.py --lib sbx --steps 20000
"""

from __future__ import annotations

import argparse
import json
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault(
    "XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--lib",
        choices=("sb3", "sbx"),
        required=True,
        help="sb3: Stable-Baselines3 (PyTorch); sbx: SBX (JAX)",
    )
    parser.add_argument(
        "--steps",
        type=int,
        default=20_000,
        help="env steps to time after a warm-up (rounded up to whole rollouts of 512)",
    )
    parser.add_argument("--env", default="Hopper-v5", help="Gymnasium env id")
    args = parser.parse_args()
    import gymnasium as gym
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    if args.lib == "sb3":
        import torch
        from stable_baselines3 import PPO

        torch.set_num_threads(1)
        activation = torch.nn.ReLU
    else:
        import flax.linen as nn
        from sbx import PPO

        activation = nn.relu
    env = VecNormalize(DummyVecEnv([lambda: gym.make(args.env)]))
    # the Zoo's Hopper settings; SBX's PPO takes no device argument (JAX picks the CPU here)
    device = {"device": "cpu"} if args.lib == "sb3" else {}
    model = PPO(
        "MlpPolicy",
        env,
        n_steps=512,
        batch_size=32,
        gamma=0.999,
        learning_rate=9.80828e-05,
        ent_coef=0.00229519,
        clip_range=0.2,
        n_epochs=5,
        gae_lambda=0.99,
        max_grad_norm=0.7,
        vf_coef=0.835671,
        policy_kwargs=dict(
            log_std_init=-2,
            ortho_init=False,
            activation_fn=activation,
            net_arch=dict(pi=[256, 256], vf=[256, 256]),
        ),
        seed=0,
        verbose=0,
        **device,
    )
    model.learn(1024)  # warm-up: first-call compilation (SBX's jit) and allocations
    done = model.num_timesteps
    started, cpu = time.perf_counter(), time.process_time()
    model.learn(args.steps, reset_num_timesteps=False)
    wall, cpu = time.perf_counter() - started, time.process_time() - cpu
    steps = model.num_timesteps - done  # whole rollouts: args.steps rounded up to n_steps
    print(
        json.dumps(
            {
                "lib": args.lib,
                "env": args.env,
                "steps": steps,
                "wall_s": round(wall, 2),
                "cpu_s": round(cpu, 2),
                "steps_per_s": round(steps / wall, 1),
            }
        )
    )


if __name__ == "__main__":
    main()
