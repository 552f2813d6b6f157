"""How well each trained value fits its own replay buffer, beside what the prior plays (#11).

    .venv/bin/python benchmarks/value_fit.py [--grid experiments/paper-lite] [--algo prhea-h20]
        [--rhea rhea-h20] [--section VALUE_FIT]

For every finished p-RHEA training of the grid, the value network of its last checkpoint
is evaluated on the observations of its replay buffer (the 20,000 most recent states, whose
targets are the discounted returns the training regressed on). Explained variance
1 - Var(target - V) / Var(target) says how much of the targets' spread the value captures;
beside it, the job's evaluation return and the grid's RHEA H=20 return on the same task.
The table goes into the NAME section of docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from docsection import write_section

from prhea.checkpoint import load, params_from
from prhea.nets import value


def mean_return(job: Path) -> tuple[float, int] | None:
    """(mean return, episodes) of a finished job's results.json, or None."""
    path = job / "results.json"
    if not path.exists():
        return None
    returns = [e["return"] for e in json.loads(path.read_text())["episodes"]]
    return float(np.mean(returns)), len(returns)


def value_fit(checkpoint: Path) -> tuple[float, float, float]:
    """(explained variance, RMSE, target std) of the value on the checkpoint's buffer."""
    _, arrays = load(checkpoint)
    size = int(arrays["buffer/size"])
    obs, targets = arrays["buffer/obs"][:size], arrays["buffer/returns"][:size]
    params = params_from(arrays, obs.shape[1], arrays["buffer/actions"].shape[1])
    predicted = np.asarray(value(params, obs), dtype=np.float64).reshape(-1)
    residual = targets - predicted
    return (
        float(1 - np.var(residual) / np.var(targets)),
        float(np.sqrt(np.mean(residual**2))),
        float(np.std(targets)),
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--grid", type=Path, default=Path("experiments/paper-lite"))
    parser.add_argument("--algo", default="prhea-h20", help="the grid's p-RHEA algorithm")
    parser.add_argument("--rhea", default="rhea-h20", help="the grid's RHEA H=20 algorithm")
    parser.add_argument("--section", default="VALUE_FIT", help="docs/benchmarks.md section")
    args = parser.parse_args()

    lines = [
        f"Command: `.venv/bin/python benchmarks/value_fit.py --grid {args.grid} "
        f"--algo {args.algo} --rhea {args.rhea}`.",
        "",
        "| task | seed | explained variance | RMSE | target std | p-RHEA return "
        "(this seed) | RHEA H=20 return |",
        "|---|---|---|---|---|---|---|",
    ]
    for checkpoint in sorted(args.grid.glob(f"*/{args.algo}/seed*/train/checkpoint.npz")):
        job = checkpoint.parents[1]
        played = mean_return(job)
        if played is None:
            continue  # a training still under way
        task = job.parents[1].name
        rhea = [r for r in map(mean_return, job.parents[1].glob(f"{args.rhea}/seed*")) if r]
        rhea_mean = (
            f"{np.average([m for m, _ in rhea], weights=[n for _, n in rhea]):.1f}" if rhea else "-"
        )
        ev, rmse, std = value_fit(checkpoint)
        lines.append(
            f"| {task} | {job.name.removeprefix('seed')} | {ev:.3f} | {rmse:.3f} | {std:.3f} "
            f"| {played[0]:.1f} ({played[1]} episodes) | {rhea_mean} |"
        )
        print(lines[-1], flush=True)
    write_section(args.section, lines)


if __name__ == "__main__":
    main()
