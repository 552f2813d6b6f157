"""The paper's value targets against a lagged value target (`train --value-target-tau`).

    .venv/bin/python benchmarks/value_target.py --env Walker2d-v5 --seeds 0 1
        [--budget 2500000] [--tau 0.02] [--runs DIR] [--use LABEL=RUN_DIR ...]
        [--given-only] [--section VALUE_TARGET] [--figure docs/value_target.png]

For each seed, one `prhea train` run with the paper's targets and one with
`--value-target-tau TAU`, into `--runs` (a run already there is resumed, or kept when it is
finished). `--use paper/0=DIR` takes an existing run for that setting and seed instead (the
grid's, say), read up to the same budget; `--use LABEL/0=DIR` with another label adds a run
of other settings, and `--given-only` trains nothing. From each run's progress.csv: its
training-episode scores and value loss per window of simulator steps, as a table in the
VALUE_TARGET section of docs/benchmarks.md and as docs/value_target.png.
"""

from __future__ import annotations

import argparse
import csv
import subprocess
import sys
from pathlib import Path

import numpy as np
from docsection import write_section

FIGURE = Path(__file__).resolve().parents[1] / "docs" / "value_target.png"
DASHES = ("-", "--", ":", "-.")


def train(env: str, seed: int, budget: int, tau: float | None, out: Path) -> None:
    if (out / "checkpoint.npz").exists():
        command = ["train", "--resume", str(out), "--budget", str(budget)]
    else:
        command = ["train", env, "--seed", str(seed), "--budget", str(budget), "--out", str(out)]
        command += [] if tau is None else ["--value-target-tau", str(tau)]
    subprocess.run([sys.executable, "-m", "prhea.cli", *command, "--no-progress"], check=True)


def read(run: Path, budget: int) -> dict[str, np.ndarray]:
    with open(run / "progress.csv") as f:
        rows = [r for r in csv.DictReader(f) if int(r["sim_steps"]) <= budget]
    return {
        key: np.array([float(r[key]) for r in rows]) for key in ("sim_steps", "score", "value_loss")
    }


def windows(series: dict[str, np.ndarray], edges: np.ndarray) -> list[str]:
    """Per window of simulator steps: the mean training score and the largest value loss."""
    cells = []
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        inside = (series["sim_steps"] > lo) & (series["sim_steps"] <= hi)
        if not inside.any():
            cells.append("-")
            continue
        loss = series["value_loss"][inside]
        loss = f"{np.nanmax(loss):.3g}" if np.isfinite(loss).any() else "-"
        cells.append(f"{series['score'][inside].mean():.0f} / {loss}")
    return cells


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="Walker2d-v5", help="task to train")
    parser.add_argument(
        "--seeds", type=int, nargs="+", default=[0, 1], help="one run per setting and seed"
    )
    parser.add_argument(
        "--budget",
        type=int,
        default=2_500_000,
        help="simulator steps per run (and how far runs are read)",
    )
    parser.add_argument(
        "--tau", type=float, default=0.02, help="the lagged runs' --value-target-tau"
    )
    parser.add_argument("--windows", type=int, default=5, help="windows of the budget")
    parser.add_argument(
        "--runs",
        type=Path,
        default=Path("runs/value-target"),
        help="where runs are trained (or resumed)",
    )
    parser.add_argument(
        "--use",
        nargs="*",
        default=[],
        metavar="LABEL=RUN_DIR",
        help="existing runs: paper/SEED or lagged/SEED instead of training it, another "
        "LABEL/SEED added under LABEL",
    )
    parser.add_argument(
        "--given-only", action="store_true", help="train nothing: only the --use runs"
    )
    parser.add_argument(
        "--section", default="VALUE_TARGET", help="section of docs/benchmarks.md to write"
    )
    parser.add_argument("--figure", type=Path, default=FIGURE, help="PNG figure to write")
    args = parser.parse_args()
    given = dict(item.split("=", 1) for item in args.use)
    settings = {"paper": None, f"tau={args.tau}": args.tau}
    runs: dict[tuple[str, int], Path] = {}
    for seed in args.seeds:
        for label, tau in settings.items():
            name = "paper" if tau is None else "lagged"
            if f"{name}/{seed}" in given:
                runs[(label, seed)] = Path(given[f"{name}/{seed}"])
                continue
            if args.given_only:
                continue
            out = args.runs / f"{args.env}-{name}-seed{seed}"
            train(args.env, seed, args.budget, tau, out)
            runs[(label, seed)] = out
    for key, run in given.items():  # runs of other settings, under their own labels
        label, seed = key.rsplit("/", 1)
        if label not in ("paper", "lagged"):
            runs[(label, int(seed))] = Path(run)
    series = {key: read(run, args.budget) for key, run in runs.items()}
    edges = np.linspace(0, args.budget, args.windows + 1)
    heads = [
        f"{lo / 1e6:.1f}-{hi / 1e6:.1f}M" for lo, hi in zip(edges[:-1], edges[1:], strict=True)
    ]
    command = (
        f"`.venv/bin/python benchmarks/value_target.py --env {args.env} --seeds "
        f"{' '.join(map(str, args.seeds))} --budget {args.budget} --tau {args.tau}"
        + (f" --windows {args.windows}" if args.windows != 5 else "")
        + (" --given-only" if args.given_only else "")
        + (f" --use {' '.join(args.use)}" if args.use else "")
        + "`"
    )
    lines = [
        f"Command: {command}. Per window of simulator steps: mean training-episode score / "
        "largest value loss.",
        "",
        "| value targets | seed | " + " | ".join(heads) + " |",
        "|---|---|" + "---|" * len(heads),
    ]
    for (label, seed), data in series.items():
        lines.append(f"| {label} | {seed} | " + " | ".join(windows(data, edges)) + " |")
    write_section(args.section, lines)
    print("\n".join(lines))
    figure(series, args.env, args.figure)


def figure(series: dict[tuple[str, int], dict[str, np.ndarray]], env: str, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from prhea.files import save_png

    fig, (top, bottom) = plt.subplots(2, 1, figsize=(8, 7), sharex=True, layout="constrained")
    labels = list(dict.fromkeys(label for label, _ in series))
    seeds = sorted({seed for _, seed in series})
    for (label, seed), data in series.items():
        # one colour per setting and one dash per seed; a single setting: one colour per seed
        if len(labels) == 1:
            style = dict(color=f"C{seeds.index(seed)}", ls="-")
        else:
            style = dict(color=f"C{labels.index(label)}", ls=DASHES[seeds.index(seed) % 4])
        x = data["sim_steps"] / 1e6
        top.plot(x, data["score"], lw=0.9, label=f"{label}, seed {seed}", **style)
        bottom.plot(x, data["value_loss"], lw=0.9, **style)
    top.set_title(f"{env}: p-RHEA training, value targets: {', '.join(labels)}")
    top.set_ylabel("training episode score")
    bottom.set_ylabel("value loss (mean squared error)")
    bottom.set_yscale("log")
    bottom.set_xlabel("simulator steps (millions)")
    for ax in (top, bottom):
        ax.grid(alpha=0.3)
    top.legend()
    save_png(fig, out)


if __name__ == "__main__":
    main()
