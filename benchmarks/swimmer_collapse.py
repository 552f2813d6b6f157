"""Why Swimmer's p-RHEA training collapses: the value overrates the mirror image (#10, #11).

    .venv/bin/python benchmarks/swimmer_collapse.py CHECKPOINT [CHECKPOINT ...]
        [--section SWIMMER_COLLAPSE]

Each CHECKPOINT is a Swimmer-v5 training checkpoint written at the end of an episode. The
script reads its value network two ways, then plays the run's next training episode:

- on the states of its replay buffer, and on the same states mirrored about the direction
  of travel (the body angle, both joint angles, the sideways velocity and the three angular
  velocities negated). Swimmer's physics is symmetric under that mirror, so a value that
  had learned the task would rate both alike;
- the share of the buffer's states with the first joint bent to the positive side;
- then a copy of the run resumes from the checkpoint (`Trainer.resume`, the run's own
  settings, 1 thread) and plays one training episode exactly as the run did, recording at
  each planning cycle V at the state it starts from and the joint's side.

The table goes into the `--section` of docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
from pathlib import Path

import numpy as np
from docsection import write_section

from prhea import checkpoint
from prhea.mlp import NumpyNets
from prhea.train import Trainer

# Swimmer-v5's observation: qpos[2:] (body angle, joint 1, joint 2), then qvel (forward and
# sideways velocity of the front tip, body and joint angular velocities)
MIRRORED = np.array([-1, -1, -1, 1, -1, -1, -1, -1], dtype=np.float64)
JOINT1 = 1


def mirror_test(arrays: dict[str, np.ndarray]) -> tuple[float, float, float]:
    """(mean V on the buffer, mean V on the mirrored buffer, share with joint 1 > 0)."""
    params = {k.removeprefix("params/"): v for k, v in arrays.items() if k[:7] == "params/"}
    nets = NumpyNets(params)
    obs = np.asarray(arrays["buffer/obs"][: int(arrays["buffer/size"])], dtype=np.float64)
    return (
        float(nets.value(obs).mean()),
        float(nets.value(obs * MIRRORED).mean()),
        float((obs[:, JOINT1] > 0).mean()),
    )


def next_episode(header: dict, path: Path) -> dict[str, float]:
    """Resume a copy of the run from `path` and play its next training episode."""
    with tempfile.TemporaryDirectory() as tmp:
        run = Path(tmp) / "run"
        run.mkdir()
        (run / "config.json").write_text(json.dumps({"config": header["config"]}))
        shutil.copy(path, run / checkpoint.FILENAME)
        trainer = Trainer.resume(run, threads=1)
        values, sides = [], []
        plan = trainer.planner.plan
        joint = trainer.env.unwrapped.data.qpos  # qpos[3] is joint 1

        def recording_plan(state):
            result = plan(state)
            obs = trainer.model.observation(state)
            values.append(float(trainer.prior.nets.value(obs[None])[0]))
            sides.append(float(np.sign(joint[3])))
            return result

        trainer.planner.plan = recording_plan
        try:
            start, loss_before = trainer.counters.episodes, trainer.counters.value_loss
            while trainer.counters.episodes == start:
                trainer._cycle()
            score, loss_after = trainer.last_score, trainer.counters.value_loss
        finally:
            trainer.close()
    sides_array = np.array(sides)
    return {
        "episode": start + 1,
        "score": score,
        "v_now": float(np.mean(values)),
        "positive_side": float((sides_array > 0).mean()),
        "loss_before": loss_before,
        "loss_after": loss_after,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoints", nargs="+", type=Path, help="Swimmer-v5 training checkpoints")
    parser.add_argument("--section", default="SWIMMER_COLLAPSE", help="docs/benchmarks.md section")
    args = parser.parse_args()
    lines = [
        "Command: `.venv/bin/python benchmarks/swimmer_collapse.py "
        + " ".join(str(p) for p in args.checkpoints)
        + "`.",
        "",
        "| checkpoint | simulator steps | V on the buffer | V on the mirrored buffer "
        "| buffer with joint 1 > 0 | next episode | its score | mean V over its cycles "
        "| its cycles with joint 1 > 0 | value loss before -> after |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for path in args.checkpoints:
        header, arrays = checkpoint.load(path)
        if header.get("kind") != "training" or header.get("env_id") != "Swimmer-v5":
            raise SystemExit(f"error: {path} is not a Swimmer-v5 training checkpoint")
        if header["counters"]["episode_length"] != 0:
            raise SystemExit(f"error: {path} was written mid-episode, not at an episode's end")
        v, v_mirrored, positive = mirror_test(arrays)
        e = next_episode(header, path)
        lines.append(
            f"| {path.name} | {header['counters']['sim_steps']:,} | {v:.3f} | {v_mirrored:.3f} "
            f"| {positive:.1%} | {e['episode']} | {e['score']:.1f} | {e['v_now']:.3f} "
            f"| {e['positive_side']:.0%} | {e['loss_before']:.5f} -> {e['loss_after']:.5f} |"
        )
        print(lines[-1], flush=True)
    write_section(args.section, lines)
    print("\n".join(lines))


if __name__ == "__main__":
    main()
