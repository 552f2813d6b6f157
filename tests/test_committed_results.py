"""The committed results stand: every saved evaluation trajectory replays, in a fresh
`gymnasium.make`, to the return its job reported."""

import json
from pathlib import Path

import pytest

from prhea.play import replay_return

EXPERIMENTS = Path(__file__).parents[1] / "experiments"
TRAJECTORIES = sorted(EXPERIMENTS.glob("*/*/*/seed*/episodes/episode*.npz"))
# one test per experiment and task, so that the workers share the replays; a summary is
# written after its trajectory, so a trajectory without one is an episode being saved
FINISHED = [p for p in TRAJECTORIES if p.with_suffix(".json").exists()]
GROUPS = sorted({p.relative_to(EXPERIMENTS).parts[:2] for p in FINISHED})


@pytest.mark.skipif(not GROUPS, reason="no committed experiments in this checkout")
@pytest.mark.parametrize("group", GROUPS, ids="/".join)
def test_every_committed_trajectory_replays_to_its_reported_return(group):
    paths = [p for p in FINISHED if p.relative_to(EXPERIMENTS).parts[:2] == group]
    for path in paths:
        reported = json.loads(path.with_suffix(".json").read_text())["return"]
        replayed, saved = replay_return(path)
        assert saved == reported, path
        assert replayed == pytest.approx(reported, rel=1e-12, abs=1e-9), path


# `prhea play --json --save-trajectories DIR` outputs kept beside a training run: DIR.json
# holds the returns, DIR/ENV-ALGO-seedS.npz the trajectories
PLAYS = sorted(p for p in EXPERIMENTS.glob("*/*/*.json") if p.with_suffix("").is_dir())


@pytest.mark.skipif(not PLAYS, reason="no committed plays in this checkout")
@pytest.mark.parametrize("play", PLAYS, ids=lambda p: str(p.relative_to(EXPERIMENTS)))
def test_every_committed_play_replays_to_its_printed_returns(play):
    printed = json.loads(play.read_text())
    folder = play.with_suffix("")
    for episode in printed["episodes"]:
        path = folder / f"{printed['env']}-{printed['algo']}-seed{episode['seed']}.npz"
        replayed, saved = replay_return(path)
        assert saved == episode["return"], path
        assert replayed == pytest.approx(saved, rel=1e-12, abs=1e-9), path
    assert len(list(folder.glob("*.npz"))) == len(printed["episodes"])
