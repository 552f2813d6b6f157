"""Ship a training run's networks as a pretrained prior, and measure it in real play.

    .venv/bin/python benchmarks/pretrained.py RUN_DIR [--episodes 5] [--seed 100] [--ship]
        [--played EARLIER.json | --played JOB/results.json]

Plays `--episodes` real episodes (seeds 100-104 by default, T = 1, H = 20, NG = 5) with the
run's final networks and prints one JSON object (the run, its budget and training time, the
returns). `--played` takes that play from an earlier output of this script, or from a grid
job's `results.json` when RUN_DIR is that job's `train/` and it played the same seeds
(`episode_seed = 100` in the grid, as `examples/priors.toml` has). With `--ship` the
weights are written to `src/prhea/pretrained/ENV.npz` (weights only, in the checkpoint
format), which `--checkpoint pretrained` loads.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

from prhea import checkpoint
from prhea.experiment import training_progress

PRETRAINED = Path(__file__).parents[1] / "src" / "prhea" / "pretrained"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="a training run directory")
    parser.add_argument("--episodes", type=int, default=5, help="real episodes to play")
    parser.add_argument(
        "--seed", type=int, default=100, help="seed of the first episode (the others count up)"
    )
    parser.add_argument(
        "--threads", type=int, default=None, help="prhea play's threads (default: all cores)"
    )
    parser.add_argument("--ship", action="store_true", help="write src/prhea/pretrained/ENV.npz")
    parser.add_argument(
        "--played",
        type=Path,
        default=None,
        help="this script's JSON output of an earlier run on the same RUN_DIR, or the "
        "results.json of the grid job whose train/ RUN_DIR is: ship its measured play instead "
        "of playing again",
    )
    args = parser.parse_args()
    header, arrays = checkpoint.load(args.run)
    env_id, config = header["env_id"], header["config"]
    steps, wall_s = training_progress(args.run)
    command = [sys.executable, "-m", "prhea.cli", "play", env_id, "--algo", "prhea"]
    command += ["--checkpoint", str(args.run), "--episodes", str(args.episodes)]
    command += ["--seed", str(args.seed), "--json", "--no-progress"]
    if args.threads:
        command += ["--threads", str(args.threads)]
    env_kwargs = config.get("env_kwargs", {})
    if env_kwargs:  # e.g. Humanoid's prior observes no contact forces
        command += ["--env-kwargs", *checkpoint.env_kwargs_options(env_kwargs)]
    budget = int(config["budget"]) or checkpoint_budget(env_id)
    if args.played is not None:
        summary = json.loads(args.played.read_text())
        if "task" in summary:  # a grid job's results.json
            summary = from_grid_job(args, summary, env_id, config, budget, steps, wall_s)
        elif summary["run"] != str(args.run) or summary["training_sim_steps"] != steps:
            raise SystemExit(f"{args.played} measured another run than {args.run}")
        if args.ship:
            ship(args, header, arrays, summary)
        print(json.dumps(summary))
        return
    played = json.loads(subprocess.run(command, capture_output=True, text=True, check=True).stdout)
    summary = summarise(args, env_id, config, budget, steps, wall_s, played)
    if args.ship:
        ship(args, header, arrays, summary)
    print(json.dumps(summary))


# What a grid job's play must have been to stand for the prior's: p-RHEA, T = 1, H = 20,
# NG = 5, CMA-ES per step, whole episodes
PRIOR_PLAY = {"kind": "prhea", "horizon": 20, "generations": 5, "planner": {}, "max_steps": None}


def from_grid_job(
    args: argparse.Namespace,
    results: dict,
    env_id: str,
    config: dict,
    budget: int,
    steps: int,
    wall_s: float,
) -> dict:
    """This script's summary of the play that a grid job recorded after its training."""
    job = args.played.resolve().parent
    if job / "train" != args.run.resolve() or results["task"] != env_id:
        raise SystemExit(f"{args.played} is not the results of the job whose run is {args.run}")
    settings = json.loads((job / "job.json").read_text())  # every setting of the job
    other = {k: settings.get(k) for k, v in PRIOR_PLAY.items() if settings.get(k) != v}
    if settings.get("budget") != budget:
        other["budget"] = settings.get("budget")
    if other:
        raise SystemExit(f"{job} did not play as the prior plays ({other}; wanted {PRIOR_PLAY})")
    if settings.get("env_kwargs", {}) != config.get("env_kwargs", {}):
        raise SystemExit(f"{job} played with other env_kwargs than {args.run}'s")
    seeds = [e["seed"] for e in results["episodes"]]
    wanted = list(range(args.seed, args.seed + args.episodes))
    if seeds != wanted:
        raise SystemExit(f"{args.played} played seeds {seeds}, not {wanted}")
    summary = summarise(args, env_id, config, budget, steps, wall_s, results)
    return {**summary, "played": str(args.played)}


def summarise(
    args: argparse.Namespace,
    env_id: str,
    config: dict,
    budget: int,
    steps: int,
    wall_s: float,
    played: dict,
) -> dict:
    """The run and its real play (`prhea play --json`'s output or a grid's results.json:
    both have `episodes`, `mean` and `std`)."""
    return {
        "env": env_id,
        "run": str(args.run),
        "seed": config["seed"],
        "budget": budget,
        "value_target_tau": config.get("value_target_tau"),
        "value_target_steps": config.get("value_target_steps"),
        "env_kwargs": config.get("env_kwargs", {}),
        "training_sim_steps": steps,
        "training_wall_s": round(wall_s),
        "returns": [round(e["return"], 1) for e in played["episodes"]],
        "mean": round(played["mean"], 1),
        "std": round(played["std"], 1),
        "play_wall_s": round(sum(e["wall_s"] for e in played["episodes"])),
    }


def ship(args: argparse.Namespace, header: dict, arrays: dict, summary: dict) -> None:
    """Write the run's weights to src/prhea/pretrained/ENV.npz, with a note of how they were
    made and what they played."""
    env_id, config, budget = header["env_id"], header["config"], summary["budget"]
    params = checkpoint.params_from(arrays, header["obs_dim"], header["action_dim"])
    tau = config.get("value_target_tau")
    options = f" --value-target-tau {tau}" if tau is not None else ""
    steps = config.get("value_target_steps")
    options += f" --value-target-steps {steps}" if steps is not None else ""
    env_kwargs = config.get("env_kwargs", {})
    if env_kwargs:
        options += " --env-kwargs " + " ".join(checkpoint.env_kwargs_options(env_kwargs))
    note = (
        f"prhea train {env_id} --seed {config['seed']}{options} ({budget / 1e6:g}M simulator "
        f"steps); real play {summary['mean']} +- {summary['std']} over seeds "
        f"{args.seed}-{args.seed + args.episodes - 1}"
    )
    checkpoint.save_weights(
        PRETRAINED / f"{env_id}.npz", env_id, header["obs_dim"], header["action_dim"],
        params, note, env_kwargs,
    )  # fmt: skip
    summary["shipped"] = str(PRETRAINED / f"{env_id}.npz")


def checkpoint_budget(env_id: str) -> int:
    from prhea.config import default_budget

    return default_budget(env_id)


if __name__ == "__main__":
    main()
