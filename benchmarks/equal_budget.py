"""p-RHEA played at RHEA H=20's simulator budget per action (NG = 20 instead of the paper's 5),
against the same prior at NG = 5, RHEA H=20 and the paper's p-RHEA: one figure
(docs/equal_budget.png) and the EQUAL_BUDGET section of docs/benchmarks.md.

    .venv/bin/python benchmarks/equal_budget.py [--runs TASK=PRIOR=NG5_JSON=NG20_JSON ...]

Each JSON is a committed `prhea play --algo prhea ... --json` output (seeds 100-104); RHEA
H=20 is the paper-lite grid's rhea-h20 cell (all its seeds, on the grid's own episode
seeds). The paper's numbers come from `prhea.report.PAPER`. Issue #11 asks for a variant
that never falls below RHEA H=20; the paper's p-RHEA spends a quarter of its budget.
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
VT = "experiments/value-target"
EB = "experiments/equal-budget"
RUNS = [
    f"Swimmer-v5=n-step seed 2={VT}/Swimmer-v5-nstep100-seed2/play-nstep100.json"
    f"={EB}/Swimmer-v5-nstep100-seed2/play-ng20.json",
]


def played(path: str) -> tuple[np.ndarray, float, int]:
    """(returns, simulator steps per executed action, NG) of a committed play."""
    play = json.loads((ROOT / path).read_text())
    returns = np.array([e["return"] for e in play["episodes"]])
    return returns, float(play["sim_steps_per_action"]), int(play["generations"])


def grid_cell(task: str, algo: str) -> tuple[np.ndarray, float]:
    """Every evaluation return of a paper-lite cell, and its simulator steps per action."""
    returns, steps, actions = [], 0, 0
    for path in sorted((GRID / task / algo).glob("seed*/results.json")):
        for e in json.loads(path.read_text())["episodes"]:
            returns.append(e["return"])
            steps, actions = steps + e["sim_steps"], actions + e["length"]
    return np.array(returns), steps / max(actions, 1)


def cell(returns: np.ndarray, per_action: float) -> str:
    return (
        f"{returns.mean():.1f} +- {returns.std():.1f} ({len(returns)} episodes; "
        f"{per_action:,.0f} steps/action)"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--runs", nargs="+", default=RUNS, metavar="TASK=PRIOR=NG5_JSON=NG20_JSON"
    )
    args = parser.parse_args()
    rows = []
    for item in args.runs:
        task, prior, low, high = item.split("=", 3)
        rows.append((task, prior, played(low), played(high), grid_cell(task, "rhea-h20")))

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(rows), figsize=(3.4 * len(rows), 3.4), squeeze=False)
    labels = ["p-RHEA\nNG = 5", "p-RHEA\nNG = 20", "RHEA H=20\n(ours)", "paper's\np-RHEA"]
    colors = ["#8c8c8c", "#1f77b4", "#2ca02c", "#d62728"]
    lines = [
        "Command: `.venv/bin/python benchmarks/equal_budget.py`. Mean +- std of real play "
        "(episodes; simulator steps per executed action), H = 20; the priors on seeds "
        "100-104, RHEA H=20 on the paper-lite grid's episode seeds.",
        "",
        "| task | prior | p-RHEA, NG = 5 (the paper's) | p-RHEA, NG = 20 | "
        "RHEA H=20, NG = 20 (ours) | paper's p-RHEA | paper's RHEA H=20 |",
        "|---|---|---|---|---|---|---|",
    ]
    for ax, (task, prior, low, high, rhea) in zip(axes[0], rows, strict=True):
        p_mean, p_std = _paper_score(PAPER["p-RHEA H=20"][task])
        r_mean, r_std = _paper_score(PAPER["RHEA H=20"][task])
        means = [low[0].mean(), high[0].mean(), rhea[0].mean(), p_mean]
        stds = [low[0].std(), high[0].std(), rhea[0].std(), p_std]
        ax.bar(range(4), means, yerr=stds, color=colors, capsize=3)
        ax.set_xticks(range(4), labels, fontsize=7)
        ax.set_title(f"{task}: {prior}", fontsize=9)
        ax.set_ylabel("return")
        assert (low[2], high[2]) == (5, 20), (task, prior)
        lines.append(
            f"| {task} | {prior} | {cell(low[0], low[1])} | {cell(high[0], high[1])} | "
            f"{cell(*rhea)} | {p_mean:g} +- {p_std:g} | {r_mean:g} +- {r_std:g} |"
        )
    fig.suptitle("Real play: p-RHEA at RHEA H=20's generations", fontsize=10)
    fig.tight_layout()
    save_png(fig, ROOT / "docs" / "equal_budget.png")
    write_section("EQUAL_BUDGET", lines)
    print("\n".join(lines))


if __name__ == "__main__":
    main()
