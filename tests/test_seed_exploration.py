"""The seed-exploration benchmark end to end on a few short episodes: its JSON and arithmetic, not its figures."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

BENCHMARK = Path(__file__).resolve().parents[1] / "benchmarks" / "seed_exploration.py"


def test_seed_exploration_writes_consistent_rows(tmp_path: Path) -> None:
    out = tmp_path / "seed_exploration.json"
    command = [sys.executable, str(BENCHMARK), "--holds", "1", "4", "--episodes", "3", "--episode-steps", "12"]
    completed = subprocess.run([*command, "--json", str(out)], capture_output=True, text=True, timeout=300)
    assert completed.returncode == 0, completed.stderr[-3000:]
    result = json.loads(out.read_text())
    assert result["env_id"] == "SafetyBullet/PointGoal1-v0"
    assert [row["seed_action_hold"] for row in result["rows"]] == [1, 4]
    for row in result["rows"]:
        assert row["episodes"] == len(row["episode_costs"]) == len(row["farthest_distances"]) == 3
        assert row["episodes_with_cost"] == sum(cost > 0 for cost in row["episode_costs"])
        assert np.isclose(row["mean_episode_cost"], np.mean(row["episode_costs"]))
        assert np.isclose(row["mean_farthest_distance"], np.mean(row["farthest_distances"]), atol=1e-4)
        # The robot moves under random actions, and never farther than its speed allows in 24 simulator steps.
        assert 0 < min(row["farthest_distances"]) and max(row["farthest_distances"]) < 2.0
    # Held actions are a different sequence of draws than i.i.d. ones: the episodes differ.
    assert result["rows"][0]["farthest_distances"] != result["rows"][1]["farthest_distances"]
