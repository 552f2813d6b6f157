"""The committed results stand: every saved evaluation trajectory replays, in a fresh
`gymnasium.make`, to the return its job reported."""

import json
from pathlib import Path

import pytest

from prhea.play import replay_return

EXPERIMENTS = Path(__file__).parents[1] / "experiments"
TRAJECTORIES = sorted(EXPERIMENTS.glob("*/*/*/seed*/episodes/episode*.npz"))


@pytest.mark.skipif(not TRAJECTORIES, reason="no committed experiments in this checkout")
def test_every_committed_trajectory_replays_to_its_reported_return():
    checked = 0
    for path in TRAJECTORIES:
        summary = path.with_suffix(".json")
        if not summary.exists():  # written after the trajectory: an episode being saved
            continue
        reported = json.loads(summary.read_text())["return"]
        replayed, saved = replay_return(path)
        assert saved == reported, path
        assert replayed == pytest.approx(reported, rel=1e-12, abs=1e-9), path
        checked += 1
    assert checked > 0
