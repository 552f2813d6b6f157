"""Does the planner find the value's errors? The value a plan promises against the value
of the state the agent then reaches (issue #11).

    .venv/bin/python benchmarks/value_optimism.py ENV [ENV ...] [--checkpoint pretrained]
        [--generations 5] [--seed 100] [--max-steps 1000] [--section VALUE_OPTIMISM]

Plays one episode as `prhea play ENV --algo prhea --checkpoint CHECKPOINT` does (the same
planner, prior and seed) and records, every step t, the state s^_{t+H} the chosen plan
ends in. Afterwards, for every t whose plan ran its full H steps and whose t + H the
episode reached:
- promised: V(s^_{t+H}), the value the planner optimised for;
- reached: V(s_{t+H}), the value of the state the agent was actually in H steps later
  (having replanned every step);
- return: the scaled discounted return actually collected from s_{t+H} to the episode's
  end, for the t + H at least 300 steps before it (gamma^300 = 0.05).
A planner that exploits the value's errors ends its plans where the value is too high:
promised - reached > 0. Differences are in units of the std of V over the episode's states.
"""

from __future__ import annotations

import argparse

import numpy as np
from docsection import write_section

from prhea.config import PlannerConfig
from prhea.evaluate import PlannerAgent
from prhea.play import check_reward


def measure(env_id: str, checkpoint: str, generations: int, seed: int, max_steps: int) -> dict:
    config = PlannerConfig(generations=generations)
    with PlannerAgent(env_id, config, checkpoint, threads=1) as agent:
        planner = agent.planner(np.random.default_rng(seed))
        obs, _ = agent.env.reset(seed=seed)
        planner.reset()
        data = agent.env.unwrapped.data
        visited, ends, full, rewards = [obs], [], [], []
        for step in range(min(max_steps, agent.episode_limit)):
            plan = planner.plan(planner.model.capture(data))
            obs, reward, terminated, truncated, _ = agent.env.step(plan.actions[0])
            check_reward(reward, plan.rewards[0], f"step {step}")
            planner.advance(1)
            visited.append(obs)
            ends.append(plan.final_obs)
            full.append(plan.length == config.horizon and not plan.terminated)
            rewards.append(float(reward))
            if terminated or truncated:
                break
        values = planner.prior.nets.value(np.array(visited, dtype=np.float64)).reshape(-1)
        promised_all = planner.prior.nets.value(np.array(ends, dtype=np.float64)).reshape(-1)
    h, steps = config.horizon, len(rewards)
    scale = float(np.std(values))
    t = np.array([i for i in range(steps) if full[i] and i + h <= steps])
    promised, reached = promised_all[t], values[t + h]
    # the return collected from each visited state, scaled and discounted as V's targets
    collected = np.zeros(steps + 1)
    for i in range(steps - 1, -1, -1):
        collected[i] = config.reward_scale * rewards[i] + config.gamma * collected[i + 1]
    far = t[t + h <= steps - 300]
    return {
        "task": env_id,
        "steps": steps,
        "return": float(np.sum(rewards)),
        "plans": len(t),
        "v_std": scale,
        "promised_minus_reached": float(np.mean(promised - reached)) / scale,
        "share_promised_higher": float(np.mean(promised > reached)),
        "reached_minus_return": (
            float(np.mean(values[far + h] - collected[far + h])) / scale if len(far) else np.nan
        ),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("envs", nargs="+", help="Gymnasium ids with a shipped prior")
    parser.add_argument("--checkpoint", default="pretrained", help="run, .npz or pretrained")
    parser.add_argument("--generations", type=int, default=5, help="NG (the paper's 5)")
    parser.add_argument("--seed", type=int, default=100, help="episode seed")
    parser.add_argument("--max-steps", type=int, default=1000, help="episode steps at most")
    parser.add_argument("--section", default="VALUE_OPTIMISM", help="docs/benchmarks.md section")
    args = parser.parse_args()
    lines = [
        f"Command: `.venv/bin/python benchmarks/value_optimism.py {' '.join(args.envs)} "
        f"--checkpoint {args.checkpoint} --generations {args.generations} --seed {args.seed} "
        f"--max-steps {args.max_steps}`.",
        "",
        "| task | return | steps | plans compared | std of V | promised - reached (std of V) "
        "| plans promising more than reached | reached - collected return (std of V) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for env_id in args.envs:
        m = measure(env_id, args.checkpoint, args.generations, args.seed, args.max_steps)
        lines.append(
            f"| {m['task']} | {m['return']:.1f} | {m['steps']} | {m['plans']} | {m['v_std']:.3f} "
            f"| {m['promised_minus_reached']:+.3f} | {m['share_promised_higher']:.0%} "
            f"| {m['reached_minus_return']:+.3f} |"
        )
        print(lines[-1], flush=True)
    write_section(args.section, lines)


if __name__ == "__main__":
    main()
