"""Real play of p-RHEA trained with n-step value targets (`--value-target-steps`) against the
same seed trained with the paper's targets, the paper's p-RHEA and RHEA H=20: one figure
(docs/nstep_plays.png) and the NSTEP_PLAYS section of docs/benchmarks.md.

    .venv/bin/python benchmarks/nstep_plays.py [--runs TASK=SEED=NSTEP_PLAY_JSON ...]

Each run is a committed `prhea play ... --json` output of an n-step run; the paper-target
run of the same task and seed is the paper-lite grid's job (its evaluation episodes, on the
grid's episode seeds, where the n-step plays are on seeds 100-104), and RHEA H=20 is the
grid's rhea-h20 cell (all its seeds). The paper's numbers come from `prhea.report.PAPER`.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from docsection import write_section

from prhea.files import save_png
from prhea.report import PAPER, _paper_score

ROOT = Path(__file__).resolve().parents[1]
GRID = ROOT / "experiments" / "paper-lite"
RUNS = [
    "Swimmer-v5=1=experiments/value-target/Swimmer-v5-nstep100-seed1/play-nstep100.json",
    "Swimmer-v5=2=experiments/value-target/Swimmer-v5-nstep100-seed2/play-nstep100.json",
    "HalfCheetah-v5=0=experiments/value-target/HalfCheetah-v5-nstep100-seed0/play-nstep100.json",
    "HalfCheetah-v5=1=experiments/value-target/HalfCheetah-v5-nstep100-seed1/play-nstep100.json",
    "HalfCheetah-v5=2=experiments/value-target/HalfCheetah-v5-nstep100-seed2/play-nstep100.json",
    "Hopper-v5=0=experiments/value-target/Hopper-v5-nstep100-seed0/play-nstep100.json",
]


def grid_returns(task: str, algo: str, seeds: list[int] | None = None) -> np.ndarray:
    """Every evaluation return of a paper-lite cell (of `seeds` only, if given)."""
    returns = []
    for path in sorted((GRID / task / algo).glob("seed*/results.json")):
        if seeds is None or int(path.parent.name.removeprefix("seed")) in seeds:
            returns += [e["return"] for e in json.loads(path.read_text())["episodes"]]
    return np.array(returns)


def cell(returns: np.ndarray) -> str:
    return f"{returns.mean():.1f} +- {returns.std():.1f} ({len(returns)})"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", nargs="+", default=RUNS, metavar="TASK=SEED=PLAY_JSON")
    args = parser.parse_args()
    rows = []
    for item in args.runs:
        task, seed, path = item.split("=", 2)
        play = json.loads((ROOT / path).read_text())
        nstep = np.array([e["return"] for e in play["episodes"]])
        paper_targets = grid_returns(task, "prhea-h20", [int(seed)])
        rhea = grid_returns(task, "rhea-h20")
        rows.append(
            (task, int(seed), nstep, paper_targets, rhea, _paper_score(PAPER["p-RHEA H=20"][task]))
        )

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(rows), figsize=(3.2 * len(rows), 3.4))
    labels = ["paper\ntargets", "n-step\nN = 100", "paper's\np-RHEA", "RHEA H=20\n(ours)"]
    colors = ["#8c8c8c", "#1f77b4", "#d62728", "#2ca02c"]
    lines = [
        "Command: `.venv/bin/python benchmarks/nstep_plays.py`. Mean +- std (episodes) of real "
        "play, NG = 5; the n-step runs on seeds 100-104, the paper-lite grid's on its own "
        "episode seeds.",
        "",
        "| task | seed | paper targets (same seed) | n-step, N = 100 (same seed) | "
        "paper's p-RHEA | RHEA H=20 (ours, all seeds) |",
        "|---|---|---|---|---|---|",
    ]
    for ax, (task, seed, nstep, paper_targets, rhea, (p_mean, p_std)) in zip(
        np.atleast_1d(axes), rows, strict=True
    ):
        means = [paper_targets.mean(), nstep.mean(), p_mean, rhea.mean()]
        stds = [paper_targets.std(), nstep.std(), p_std, rhea.std()]
        ax.bar(range(4), means, yerr=stds, color=colors, capsize=3)
        ax.set_xticks(range(4), labels, fontsize=7)
        ax.set_title(f"{task}, training seed {seed}", fontsize=9)
        ax.set_ylabel("return")
        lines.append(
            f"| {task} | {seed} | {cell(paper_targets)} | {cell(nstep)} | {p_mean:g} +- "
            f"{p_std:g} | {cell(rhea)} |"
        )
    fig.suptitle("Real play: the paper's value targets against n-step targets", fontsize=10)
    fig.tight_layout()
    save_png(fig, ROOT / "docs" / "nstep_plays.png")
    write_section("NSTEP_PLAYS", lines)
    print("\n".join(lines))


if __name__ == "__main__":
    main()
