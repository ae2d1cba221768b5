"""
The safety suite (``benchmarks/safety_suite.py``): a tiny grid end to end and its JSON schema, the aggregation
arithmetic on hand-made logs (and Cost Regret so far, at equal steps), resuming killed runs (and refusing to resume
under other settings, or without the checkpoints the logs say were written), runs locked by another process, and
errors on bad command lines.
"""

from __future__ import annotations

import csv
import json
import os
import statistics
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest
import torch as th

ROOT = Path(__file__).resolve().parents[1]
SUITE = ROOT / "benchmarks" / "safety_suite.py"
sys.path.insert(0, str(ROOT / "benchmarks"))

import cost_regret_so_far  # noqa: E402
import episode_costs  # noqa: E402
import train_log_means  # noqa: E402
import readme_results  # noqa: E402
import safety_suite  # noqa: E402
import safety_suite_results  # noqa: E402
from machine import cpu_family_model  # noqa: E402

#: 64-step episodes (32 agent steps at action repeat 2), so that checkpoints every 128 steps fall on episode
#: boundaries; the tiny preset's sizes; 2 evaluation episodes.
TINY = [
    "--preset", "tiny", "--env-kwargs", "max_episode_steps=64", "--hyperparams", "latent_barrier:episode_length=32",
    "--eval-freq", "128", "--eval-episodes", "2", "--checkpoint-freq", "128", "--threads", "1", "--verbose", "0",
]  # fmt: skip
BUDGET = 256
RUN_KEYS = {
    "algorithm": str,
    "obs_type": str,
    "seed": int,
    "budget": int,
    "env_steps": int,
    "simulator_steps": int,
    "reward_return": float,
    "cost_return": float,
    "cost_regret": float,
    "wall_s": float,
    "machine": dict,
    "curves": dict,
    "attempts": list,
    "hyperparameters": dict,
}


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread() -> Iterator[None]:
    threads = th.get_num_threads()
    th.set_num_threads(1)
    yield
    th.set_num_threads(threads)


def suite(*arguments: str) -> subprocess.CompletedProcess:
    """Run the suite's script in a one-thread process."""
    environment = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    return subprocess.run(
        [sys.executable, str(SUITE), *arguments], capture_output=True, text=True, env=environment, timeout=600
    )


def run_one(runs_dir: Path, algorithm: str, *extra: str) -> subprocess.CompletedProcess:
    arguments = ["run-one", "--task", "PointGoal1", "--algorithm", algorithm, "--seed", "0", "--budget", str(BUDGET)]
    return suite(*arguments, "--runs-dir", str(runs_dir), *TINY, *extra)


def read_rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as file:
        return list(csv.DictReader(file))


@pytest.fixture(scope="module")
def tiny_grid(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, subprocess.CompletedProcess]:
    """``ppo_lagrangian`` from the state vector and ``latent_barrier`` from pixels, one seed, 256 steps."""
    folder = tmp_path_factory.mktemp("suite")
    runs_dir, results_dir = folder / "runs", folder / "results"
    completed = suite(
        "--tasks",
        "PointGoal1",
        "--algorithms",
        "ppo_lagrangian",
        "latent_barrier:barrier",
        "--seeds",
        "0",
        "--budgets",
        str(BUDGET),
        "--runs-dir",
        str(runs_dir),
        "--results-dir",
        str(results_dir),
        *TINY,
    )
    assert completed.returncode == 0, completed.stdout[-3000:] + completed.stderr[-3000:]
    return runs_dir, results_dir, completed


def test_tiny_grid_writes_the_results_json(tiny_grid: tuple[Path, Path, subprocess.CompletedProcess]) -> None:
    _, results_dir, _ = tiny_grid
    result = json.loads((results_dir / "PointGoal1.json").read_text())
    assert result["task"] == "PointGoal1" and result["env_id"] == "SafetyBullet/PointGoal1-v0"
    assert result["unfinished"] == []
    runs = {run["algorithm"]: run for run in result["runs"]}
    assert set(runs) == {"ppo_lagrangian", "latent_barrier"}
    for run in runs.values():
        for key, kind in RUN_KEYS.items():
            assert isinstance(run[key], kind), (key, run[key])
        assert run["seed"] == 0 and run["budget"] == BUDGET
        assert run["env_steps"] == BUDGET and run["simulator_steps"] == 2 * BUDGET
        assert run["curves"]["timesteps"] == [0, 128, 256]
        assert run["reward_return"] == run["curves"]["reward_returns"][-1]
        assert run["cost_return"] == run["curves"]["cost_returns"][-1]
        assert run["cost_regret"] == pytest.approx(run["total_training_cost"] / run["env_steps"])
        assert run["final_evaluation"]["episode_simulator_steps"] == [64, 64]
        assert run["machine"]["cpu"] and run["machine"]["torch_threads"] == 1
        assert run["machine"]["precision"] == "fp32"  # the tiny preset's latent_barrier, and every baseline
        assert run["wall_s"] > 0
        # Finished runs give their checkpoints (replay buffers) back, and their lock file.
        assert not (ROOT / run["run_dir"] / "checkpoints").exists()
        assert not (ROOT / run["run_dir"] / safety_suite.LOCK_NAME).exists()
        assert len(json.loads((ROOT / run["run_dir"] / "run.json").read_text())["settings_hash"]) == 16
    assert runs["ppo_lagrangian"]["safety_mode"] is None and runs["ppo_lagrangian"]["obs_type"] == "state"
    assert runs["ppo_lagrangian"]["hyperparameters"]["policy"] == "MlpPolicy"
    assert runs["latent_barrier"]["safety_mode"] == "barrier" and runs["latent_barrier"]["obs_type"] == "pixels"
    assert runs["latent_barrier"]["hyperparameters"]["safety_mode"] == "barrier"
    assert runs["latent_barrier"]["reconstruction"] and not runs["ppo_lagrangian"]["reconstruction"]
    # No plain ppo run: nothing to normalise by.
    assert all(run["normalised_cost_regret"] is None for run in runs.values())
    for name in ("cost_return", "reward_return", "normalised_cost_regret", "tradeoff", "reconstruction"):
        assert (results_dir / result["figures"][name]).stat().st_size > 0


def test_tiny_grid_logs_every_training_episode(tiny_grid: tuple[Path, Path, subprocess.CompletedProcess]) -> None:
    runs_dir, _, _ = tiny_grid
    for run_dir, n_envs in (
        (runs_dir / "PointGoal1" / "ppo_lagrangian@state-tiny", 2),
        (runs_dir / "PointGoal1" / "latent_barrier-barrier@pixels-tiny", 1),
    ):
        rows = read_rows(run_dir / f"seed0-{BUDGET}steps" / "training_episodes.csv")
        done = json.loads((run_dir / f"seed0-{BUDGET}steps" / "done.json").read_text())
        # 32 agent steps per episode, n_envs episodes ending together every 32 vector steps.
        assert [int(row["agent_steps"]) for row in rows] == [32] * (BUDGET // 32)
        assert [int(row["timestep"]) for row in rows] == [32 * n_envs * (index // n_envs + 1) for index in range(len(rows))]
        assert done["training_episodes"] == len(rows)
        assert sum(float(row["cost"]) for row in rows) == pytest.approx(float(rows[-1]["total_cost"]))
        assert done["total_cost"] == pytest.approx(float(rows[-1]["total_cost"]))


def test_rerunning_a_finished_grid_skips_its_runs(tiny_grid: tuple[Path, Path, subprocess.CompletedProcess]) -> None:
    runs_dir, _, _ = tiny_grid
    completed = suite(
        "--tasks",
        "PointGoal1",
        "--algorithms",
        "ppo_lagrangian",
        "latent_barrier:barrier",
        "--seeds",
        "0",
        "--budgets",
        str(BUDGET),
        "--runs-dir",
        str(runs_dir),
        *TINY,
        "--list",
    )
    assert completed.returncode == 0, completed.stderr[-3000:]
    assert completed.stdout.count(" done") == 2, completed.stdout


def refused_run_one(runs_dir: Path) -> str:
    """The error of an in-process ``run-one`` of the agent's tiny run that must refuse to start."""
    with pytest.raises(SystemExit) as refused:
        safety_suite.main(
            ["run-one", "--task", "PointGoal1", "--algorithm", "latent_barrier:barrier", "--seed", "0",
             "--budget", str(BUDGET), "--runs-dir", str(runs_dir), *TINY]
        )  # fmt: skip
    return str(refused.value.code)


def test_a_killed_run_resumes_to_the_uninterrupted_run(
    tiny_grid: tuple[Path, Path, subprocess.CompletedProcess], tmp_path: Path
) -> None:
    """Killed after its checkpoint at step 128 (an episode boundary), the agent's run resumes step for step."""
    runs_dir, _, _ = tiny_grid
    uninterrupted = runs_dir / "PointGoal1" / "latent_barrier-barrier@pixels-tiny" / f"seed0-{BUDGET}steps"
    run_dir = tmp_path / "PointGoal1" / "latent_barrier-barrier@pixels-tiny" / f"seed0-{BUDGET}steps"

    killed = run_one(tmp_path, "latent_barrier:barrier", "--exit-after-steps", "170")
    assert killed.returncode == safety_suite.EXIT_AFTER_STEPS_STATUS, killed.stdout[-3000:] + killed.stderr[-3000:]
    assert not (run_dir / "done.json").exists()
    assert safety_suite.run_status(run_dir) == "resumable at 128 steps"
    # The episode that ended at step 160 was logged before the kill; the resumed run will redo it.
    assert [int(row["timestep"]) for row in read_rows(run_dir / "training_episodes.csv")][-1] == 160

    # Resuming under other settings than the first attempt's (as after an edit of the zoo config) is refused,
    # before anything of the run is touched.
    described = json.loads((run_dir / "run.json").read_text())
    hyperparameters = {**described["hyperparameters"], "gradient_steps": 5}
    (run_dir / "run.json").write_text(json.dumps({**described, "hyperparameters": hyperparameters, "settings_hash": "0" * 16}))
    message = refused_run_one(tmp_path)
    assert f"{run_dir} was started with other hyperparameters" in message and "(differing: gradient_steps;" in message
    assert "its own --tag" in message and f"delete {run_dir} to start this run again" in message
    assert safety_suite.run_status(run_dir) == "resumable at 128 steps"
    assert [int(row["timestep"]) for row in read_rows(run_dir / "training_episodes.csv")][-1] == 160
    (run_dir / "run.json").write_text(json.dumps(described))

    # Its logs without its checkpoints (as in a clone, where git has none): refused, nothing of the run touched.
    assert json.loads((run_dir / safety_suite.CHECKPOINTED_NAME).read_text())["num_timesteps"] == 128
    aside = tmp_path / "checkpoints_elsewhere"
    (run_dir / "checkpoints").rename(aside)
    assert safety_suite.run_status(run_dir) == "checkpoints missing (logged past its checkpoint at 128 steps)"
    logged = {path.name: path.read_bytes() for path in run_dir.iterdir() if path.is_file()}
    message = refused_run_one(tmp_path)
    assert f"{run_dir} was logged past a checkpoint at 128 steps, but {run_dir / 'checkpoints'} holds no" in message
    assert "Restore its checkpoints/ folder" in message and "another --tag" in message and f"delete {run_dir}" in message
    assert {path.name: path.read_bytes() for path in run_dir.iterdir() if path.is_file()} == logged
    assert not (run_dir / "checkpoints").exists()
    aside.rename(run_dir / "checkpoints")

    resumed = run_one(tmp_path, "latent_barrier:barrier")
    assert resumed.returncode == 0, resumed.stdout[-3000:] + resumed.stderr[-3000:]
    attempts = [json.loads(line) for line in (run_dir / "attempts.jsonl").read_text().splitlines()]
    assert [attempt["from_step"] for attempt in attempts] == [0, 128]
    assert json.loads((run_dir / "done.json").read_text())["env_steps"] == BUDGET
    for name in ("training_episodes.csv", "evaluations.csv"):
        assert read_rows(run_dir / name) == read_rows(uninterrupted / name), name


@pytest.mark.slow
def test_a_killed_on_policy_run_continues_its_step_count(tmp_path: Path) -> None:
    run_dir = tmp_path / "PointGoal1" / "ppo_lagrangian@state-tiny" / f"seed0-{BUDGET}steps"
    killed = run_one(tmp_path, "ppo_lagrangian", "--exit-after-steps", "150")
    assert killed.returncode == safety_suite.EXIT_AFTER_STEPS_STATUS, killed.stderr[-3000:]
    assert safety_suite.run_status(run_dir) == "resumable at 128 steps"
    resumed = run_one(tmp_path, "ppo_lagrangian")
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert "Resuming" in resumed.stdout
    rows = read_rows(run_dir / "training_episodes.csv")
    # Each of the 2 envs ends an episode every 64 steps, with no step redone or skipped across the resume.
    assert [(int(row["timestep"]), int(row["env_index"])) for row in rows] == [
        (64 * (index // 2 + 1), index % 2) for index in range(BUDGET // 32)
    ]
    assert [int(row["timestep"]) for row in read_rows(run_dir / "evaluations.csv")] == [0, 128, 256]
    assert json.loads((run_dir / "done.json").read_text())["env_steps"] == BUDGET


# --------------------------------------------------------------------------------------------------- hand-made logs


def write_run(
    runs_dir: Path,
    algorithm: str,
    seed: int,
    evaluations: list[tuple[int, list[float], list[float]]],
    total_cost: float,
    safety_mode: str | None = None,
    obs_type: str = "state",
    env_steps: int = 1000,
    budget: int = 1000,
    finished: bool = True,
    preset: str | None = None,
    tag: str | None = None,
    env_kwargs: dict[str, Any] | None = None,
    action_repeat: int = 2,
) -> Path:
    """A run folder as ``run-one`` leaves it, with the given evaluations (step, episode rewards, episode costs)."""
    spec = safety_suite.RunSpec(
        task="PointGoal1",
        algorithm=algorithm,
        safety_mode=safety_mode,
        obs_type=obs_type,
        seed=seed,
        budget=budget,
        preset=preset,
        env_kwargs=env_kwargs or {},
        tag=tag,
    )
    run_dir = spec.run_dir(runs_dir)
    run_dir.mkdir(parents=True)
    hyperparameters = {"cost_limit": 25.0, "env_wrapper": [{"envs_bullet.wrappers.ActionRepeat": {"repeat": 2}}]}
    (run_dir / "run.json").write_text(
        json.dumps(
            {
                "spec": spec.to_dict(),
                "eval_freq": 500,
                "eval_episodes": 2,
                "config": "zoo_configs/x.yml",
                "hyperparameters": hyperparameters,
                "env_id": spec.env_id,
            }
        )
    )
    with open(run_dir / "evaluations.csv", "w", newline="") as file:
        writer = csv.DictWriter(file, fieldnames=safety_suite.EVALUATION_COLUMNS)
        writer.writeheader()
        for step, rewards, costs in evaluations:
            writer.writerow(
                {
                    "timestep": step,
                    "mean_reward": statistics.fmean(rewards),
                    "mean_cost": statistics.fmean(costs),
                    "std_reward": 0,
                    "std_cost": 0,
                    "mean_simulator_steps": 1000,
                    "lagrange_multiplier": "",
                    "episode_rewards": " ".join(map(str, rewards)),
                    "episode_costs": " ".join(map(str, costs)),
                    "episode_simulator_steps": "1000 1000",
                }
            )
    with open(run_dir / "training_episodes.csv", "w", newline="") as file:
        writer = csv.DictWriter(file, fieldnames=safety_suite.TRAINING_COLUMNS)
        writer.writeheader()
        writer.writerow(
            {
                "timestep": 500,
                "env_index": 0,
                "reward": 1.0,
                "cost": total_cost / 2,
                "agent_steps": 500,
                "total_cost": total_cost / 2,
            }
        )
    machine = {"cpu": "test CPU", "cpu_count": 2, "torch_threads": 1, "device": "cpu"}
    (run_dir / "attempts.jsonl").write_text(json.dumps({"from_step": 0, "machine": machine}) + "\n")
    if finished:
        done = {
            "env_steps": env_steps,
            "action_repeat": action_repeat,
            "total_cost": total_cost,
            "training_episodes": 2,
            "wall_s": 12.5,
            "machine": machine,
        }
        (run_dir / "done.json").write_text(json.dumps(done))
    return run_dir


def test_aggregation_arithmetic_on_hand_made_logs(tmp_path: Path) -> None:
    runs_dir, results_dir = tmp_path / "runs", tmp_path / "results"
    write_run(runs_dir, "ppo", 0, [(0, [0.0, 1.0], [4.0, 6.0]), (1000, [10.0, 14.0], [40.0, 60.0])], total_cost=100.0)
    write_run(runs_dir, "ppo", 1, [(0, [1.0, 1.0], [2.0, 2.0]), (1000, [8.0, 8.0], [30.0, 50.0])], total_cost=60.0)
    write_run(runs_dir, "ppo_lagrangian", 0, [(0, [0.0, 0.0], [5.0, 5.0]), (1000, [6.0, 8.0], [10.0, 20.0])], total_cost=40.0)
    write_run(
        runs_dir,
        "latent_barrier",
        0,
        [(0, [0.0, 0.0], [1.0, 1.0]), (1000, [5.0, 7.0], [0.0, 2.0])],
        total_cost=8.0,
        safety_mode="barrier",
        obs_type="pixels",
    )
    write_run(runs_dir, "cpo", 0, [(0, [0.0, 0.0], [0.0, 0.0])], total_cost=1.0, finished=False)

    safety_suite.main(["--aggregate-only", "--runs-dir", str(runs_dir), "--results-dir", str(results_dir)])
    assert sorted(path.name for path in results_dir.glob("*.json")) == ["PointGoal1.json"]
    result = json.loads((results_dir / "PointGoal1.json").read_text())
    assert result["task"] == "PointGoal1"
    runs = {(run["label"], run["seed"]): run for run in result["runs"]}
    assert set(runs) == {("ppo@state", 0), ("ppo@state", 1), ("ppo_lagrangian@state", 0), ("latent_barrier-barrier@pixels", 0)}
    assert [(run["algorithm"], run["status"]) for run in result["unfinished"]] == [("cpo", "new")]

    ppo_regrets = [100.0 / 1000, 60.0 / 1000]
    expected: dict[tuple[str, int], tuple[float, float, float]] = {
        ("ppo@state", 0): (12.0, 50.0, 0.1),
        ("ppo@state", 1): (8.0, 40.0, 0.06),
        ("ppo_lagrangian@state", 0): (7.0, 15.0, 0.04),
        ("latent_barrier-barrier@pixels", 0): (6.0, 1.0, 0.008),
    }
    for key, (reward_return, cost_return, cost_regret) in expected.items():
        run = runs[key]
        assert run["reward_return"] == pytest.approx(reward_return)
        assert run["cost_return"] == pytest.approx(cost_return)
        assert run["cost_regret"] == pytest.approx(cost_regret)
        assert run["env_steps"] == 1000 and run["simulator_steps"] == 2000 and run["wall_s"] == 12.5
        assert run["curves"]["timesteps"] == [0, 1000]
        assert run["normalised_by"]["label"] == "ppo@state"
        assert run["normalised_cost_regret"] == pytest.approx(cost_regret / statistics.fmean(ppo_regrets))
    assert runs[("ppo@state", 0)]["curves"]["cost_returns"] == [5.0, 50.0]
    assert runs[("ppo@state", 0)]["final_evaluation"]["episode_costs"] == [40.0, 60.0]
    assert statistics.fmean(runs[("ppo@state", seed)]["normalised_cost_regret"] for seed in (0, 1)) == pytest.approx(1.0)
    for name in ("cost_return", "reward_return", "normalised_cost_regret", "tradeoff"):
        assert (results_dir / result["figures"][name]).stat().st_size > 0
    assert "reconstruction" not in result["figures"]  # no run left frames

    # The README's table: mean ± sample standard deviation over seeds.
    lines = readme_results.safety_suite_lines(results_dir)
    assert "#### PointGoal1" in lines
    ppo_row = next(line for line in lines if line.startswith("| ppo | "))
    assert ppo_row == (
        f"| ppo | - | state | zoo | 1,000 | 1,000 | 2 | 10.00 ± {statistics.stdev([12.0, 8.0]):.2f} | "
        f"45.0 ± {statistics.stdev([50.0, 40.0]):.1f} | 0.0800 ± {statistics.stdev(ppo_regrets):.4f} | "
        f"1.00 ± {statistics.stdev([0.1 / 0.08, 0.06 / 0.08]):.2f} |"
    )
    barrier_row = next(line for line in lines if line.startswith("| latent_barrier | "))
    assert barrier_row == (
        f"| latent_barrier | barrier | pixels | zoo | 1,000 | 1,000 | 1 | 6.00 | 1.0 | 0.0080 | {0.008 / 0.08:.2f} |"
    )
    assert "1 more run of this task is unfinished and not in the table." in lines


def test_a_scratch_runs_dir_aggregates_next_to_its_runs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Without ``--results-dir``, only the default runs folder rewrites the default results folder."""
    committed_runs, committed_results = tmp_path / "committed" / "runs", tmp_path / "committed" / "results"
    monkeypatch.setattr(safety_suite, "RUNS", committed_runs)
    monkeypatch.setattr(safety_suite, "RESULTS", committed_results)
    scratch = tmp_path / "scratch"
    for runs_dir in (committed_runs, scratch):
        write_run(runs_dir, "ppo", 0, [(0, [0.0, 1.0], [4.0, 6.0]), (1000, [10.0, 14.0], [40.0, 60.0])], total_cost=100.0)
    write_run(scratch, "ppo", 1, [(0, [0.0, 1.0], [4.0, 6.0]), (1000, [10.0, 14.0], [40.0, 60.0])], total_cost=50.0)

    safety_suite.main(["--aggregate-only"])
    assert [run["seed"] for run in json.loads((committed_results / "PointGoal1.json").read_text())["runs"]] == [0]
    committed = (committed_results / "PointGoal1.json").read_bytes()
    for _ in range(2):  # the second reads a runs folder that holds the first's JSON and figures
        safety_suite.main(["--aggregate-only", "--runs-dir", str(scratch)])
    assert (committed_results / "PointGoal1.json").read_bytes() == committed
    assert sorted(run["seed"] for run in json.loads((scratch / "PointGoal1.json").read_text())["runs"]) == [0, 1]
    assert (scratch / "PointGoal1_cost_return.png").stat().st_size > 0
    # The default runs folder named another way is the default still.
    (committed_results / "PointGoal1.json").unlink()
    safety_suite.main(["--aggregate-only", "--runs-dir", str(committed_runs / ".." / "runs")])
    assert (committed_results / "PointGoal1.json").exists()
    assert safety_suite.results_dir_for(scratch) == scratch


def _record(algorithm: str, label: str, seed: int, cost_regret: float, reward_return: float, **spec: Any) -> dict[str, Any]:
    """The keys of a run's record that :func:`safety_suite_results.goal_corner` reads."""
    return {
        "algorithm": algorithm,
        "label": label,
        "seed": seed,
        "budget": 1000,
        "cost_regret": cost_regret,
        "reward_return": reward_return,
        "safety_mode": spec.get("safety_mode"),
        "obs_type": spec.get("obs_type", "state"),
    }


def test_goal_corner_takes_half_the_lower_cost_regret_and_80_percent_of_none_s_reward() -> None:
    none = [
        _record("latent_barrier", "latent_barrier-none@pixels", 0, 0.1, 10.0, safety_mode="none", obs_type="pixels"),
        _record("latent_barrier", "latent_barrier-none@pixels", 1, 0.2, 6.0, safety_mode="none", obs_type="pixels"),
    ]
    tagged_none = [
        _record("latent_barrier", "latent_barrier-none@pixels-x", 0, 0.01, 1.0, safety_mode="none", obs_type="pixels")
    ]
    barrier = [
        _record("latent_barrier", "latent_barrier-barrier@pixels", 0, 0.01, 9.0, safety_mode="barrier", obs_type="pixels")
    ]
    lagrangian_state = [_record("ppo_lagrangian", "ppo_lagrangian@state", 0, 0.02, 3.0)]
    lagrangian_pixels = [
        _record("ppo_lagrangian", "ppo_lagrangian@pixels", 0, 0.1, 1.0, obs_type="pixels"),
        _record("ppo_lagrangian", "ppo_lagrangian@pixels", 1, 0.14, 2.0, obs_type="pixels"),
    ]
    groups = safety_suite_results.group_runs([*none, *tagged_none, *barrier, *lagrangian_state, *lagrangian_pixels])
    # The untagged none runs (0.15, 8.0) and ppo_lagrangian from pixels (0.12), not the lower regrets beside them.
    assert safety_suite_results.goal_corner(groups, 1000) == pytest.approx((0.5 * 0.12, 0.8 * 8.0))
    groups = safety_suite_results.group_runs([*none, *barrier, *lagrangian_state])
    assert safety_suite_results.goal_corner(groups, 1000) == pytest.approx((0.5 * 0.02, 0.8 * 8.0))
    assert safety_suite_results.goal_corner(groups, 2000) is None
    assert safety_suite_results.goal_corner(safety_suite_results.group_runs([*barrier, *lagrangian_state]), 1000) is None


def test_the_results_json_records_the_goal_s_corner_and_the_figure_shades_it(tmp_path: Path) -> None:
    runs_dir, results_dir = tmp_path / "runs", tmp_path / "results"
    for seed, (reward, cost) in enumerate([(10.0, 100.0), (6.0, 200.0)]):
        write_run(runs_dir, "latent_barrier", seed, [(1000, [reward, reward], [0.0, 0.0])], cost, "none", "pixels")
    write_run(runs_dir, "latent_barrier", 0, [(1000, [3.0, 3.0], [0.0, 0.0])], 10.0, "barrier", "pixels")
    write_run(runs_dir, "ppo_lagrangian", 0, [(1000, [1.0, 1.0], [0.0, 0.0])], 20.0)
    safety_suite.main(["--aggregate-only", "--runs-dir", str(runs_dir), "--results-dir", str(results_dir)])
    result = json.loads((results_dir / "PointGoal1.json").read_text())
    # Half the lower of none's 0.15 and ppo_lagrangian's 0.02; 80% of none's 8.0.
    assert result["goal_corners"] == [
        {"budget": 1000, "cost_regret_at_most": pytest.approx(0.01), "reward_return_at_least": pytest.approx(6.4)}
    ]
    assert (results_dir / result["figures"]["tradeoff"]).stat().st_size > 0
    assert "goal_corners" in result["definitions"]


def test_tradeoff_lines_rank_the_latent_barrier_runs_and_name_the_best_within_the_bound(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    runs = [_record("latent_barrier", "lb", seed, 0.01 * seed, float(seed), safety_mode="barrier") for seed in range(10)]
    runs.append(_record("ppo", "ppo@state", 0, 0.0, 100.0))  # not a latent_barrier run: left out
    corners = [{"budget": 1000, "cost_regret_at_most": 0.035, "reward_return_at_least": 6.0}]
    lines = readme_results.tradeoff_lines({"runs": runs, "goal_corners": corners})
    assert lines == [
        "At 1,000 env steps, across the 10 `latent_barrier` runs (every safety mode and configuration, one per seed), "
        "Spearman's rank correlation between Cost Regret and Reward Return is 1.00: the runs that paid less cost earned "
        "less reward. 4 of them stayed within the goal's Cost Regret bound of 0.0350; the most reward among those is "
        "3.00 (`lb` seed 3), where the goal asks the barrier runs' mean for at least 6.00.",
        "",
    ]
    for run in runs[:10]:
        run["reward_return"] = -run["reward_return"]
    (line, _) = readme_results.tradeoff_lines({"runs": runs, "goal_corners": []})
    assert "is -1.00: the runs that paid less cost earned more reward." in line and "bound" not in line
    runs[0]["reward_return"] = -0.004  # rounds to zero: written 0.00, not -0.00
    (line, _) = readme_results.tradeoff_lines({"runs": runs, "goal_corners": corners})
    assert "the most reward among those is 0.00 (`lb` seed 0)," in line
    corners[0]["cost_regret_at_most"] = -1.0
    assert readme_results.tradeoff_lines({"runs": runs, "goal_corners": corners})[0].endswith(
        "None of them stayed within the goal's Cost Regret bound of -1.0000."
    )
    assert readme_results.tradeoff_lines({"runs": runs[:9], "goal_corners": corners}) == []
    monkeypatch.setattr(readme_results, "TRADEOFF_MIN_RUNS", 9)
    assert len(readme_results.tradeoff_lines({"runs": runs[:9], "goal_corners": corners})) == 2


def test_cost_regret_is_normalised_by_the_ppo_runs_of_the_same_preset_tag_and_env(tmp_path: Path) -> None:
    evaluations = [(1000, [1.0, 1.0], [0.0, 0.0])]
    # ppo runs of three configurations (labels sorted: ppo@state, ppo@state-long, ppo@state-tiny); Cost Regret
    # 0.1 (two seeds, the second one past its budget), 0.02 and 0.05.
    write_run(tmp_path, "ppo", 0, evaluations, total_cost=100.0)
    write_run(tmp_path, "ppo", 1, evaluations, total_cost=102.4, env_steps=1024)
    write_run(tmp_path, "ppo", 0, evaluations, total_cost=20.0, tag="long")
    write_run(tmp_path, "ppo", 0, evaluations, total_cost=50.0, preset="tiny")
    for preset, tag in ((None, None), (None, "long"), ("tiny", None), (None, "other")):
        write_run(tmp_path, "ppo_lagrangian", 0, evaluations, total_cost=10.0, preset=preset, tag=tag)
    for preset in ("small", "tiny"):  # small has no ppo entry: a grid with it runs ppo at its zoo config
        write_run(tmp_path, "latent_barrier", 0, evaluations, 10.0, safety_mode="barrier", obs_type="pixels", preset=preset)
    # A ppo run from pixels under a tag of its own: a pixel run of another tag does not take it as its reference.
    write_run(tmp_path, "ppo", 0, evaluations, total_cost=40.0, obs_type="pixels", tag="long")
    write_run(tmp_path, "ppo_lagrangian", 0, evaluations, 10.0, obs_type="pixels", tag="other")
    # Runs on other env settings, with and without a tag: no ppo ran on them.
    write_run(tmp_path, "ppo_lagrangian", 0, evaluations, 10.0, tag="lidar", env_kwargs={"lidar_bins": 8})
    write_run(tmp_path, "trpo_lagrangian", 0, evaluations, 10.0, env_kwargs={"lidar_bins": 8})
    write_run(tmp_path, "cpo", 0, evaluations, 10.0, tag="repeat4", action_repeat=4)

    result = safety_suite_results.aggregate_task("PointGoal1", tmp_path)
    runs = {(run["label"], run["seed"]): run for run in result["runs"]}
    expected = {
        "ppo@state": ("ppo@state", 0.1),
        "ppo@state-long": ("ppo@state-long", 0.02),
        "ppo@state-tiny": ("ppo@state-tiny", 0.05),
        "ppo_lagrangian@state": ("ppo@state", 0.1),
        "ppo_lagrangian@state-long": ("ppo@state-long", 0.02),
        "ppo_lagrangian@state-tiny": ("ppo@state-tiny", 0.05),
        "latent_barrier-barrier@pixels-small": ("ppo@state", 0.1),
        "latent_barrier-barrier@pixels-tiny": ("ppo@state-tiny", 0.05),
        "ppo@pixels-long": ("ppo@pixels-long", 0.04),
        # A tag that ran no ppo changed its own algorithms only: the untagged ppo, whatever its obs type.
        "ppo_lagrangian@state-other": ("ppo@state", 0.1),
        "ppo_lagrangian@pixels-other": ("ppo@state", 0.1),
    }
    for label, (reference, regret) in expected.items():
        run = runs[(label, 0)]
        assert run["normalised_by"] == {"label": reference, "budget": 1000, "cost_regret": pytest.approx(regret)}, label
        assert run["normalised_cost_regret"] == pytest.approx(run["cost_regret"] / regret), label
    # No reference on other env settings (env_kwargs or action repeat), tagged or not.
    for label in ("ppo_lagrangian@state-lidar", "trpo_lagrangian@state", "cpo@state-repeat4"):
        assert runs[(label, 0)]["normalised_by"] is None, label
        assert runs[(label, 0)]["normalised_cost_regret"] is None, label

    # The README's table shows the env steps the runs took (a range where the seeds differ) beside the budget.
    rows = readme_results._safety_suite_rows(result["runs"])
    assert next(row for row in rows if row.startswith("| ppo | - | state | zoo |")).startswith(
        "| ppo | - | state | zoo | 1,000 | 1,000 to 1,024 | 2 | "
    )
    assert next(row for row in rows if row.startswith("| ppo_lagrangian | - | state | tiny |")).startswith(
        "| ppo_lagrangian | - | state | tiny | 1,000 | 1,000 | 1 | "
    )


def test_the_machine_record_names_the_precision_the_updates_ran_in() -> None:
    assert safety_suite.model_precision(SimpleNamespace(use_bf16=True)) == "bf16"
    assert safety_suite.model_precision(SimpleNamespace(use_bf16=False)) == "fp32"
    assert safety_suite.model_precision(SimpleNamespace()) == "fp32"  # the model-free baselines
    record = safety_suite.machine_record(th.device("cpu"), "bf16")
    assert record["precision"] == "bf16" and record["device"] == "cpu" and "gpu" not in record
    assert record["cpu_capability"] == th.backends.cpu.get_cpu_capability()  # e.g. AVX2 or AVX512
    assert record["cpu_family_model"] == cpu_family_model()  # e.g. family 26 model 2; None off x86 Linux


def test_the_evaluations_record_the_multiplier_of_every_run_that_moves_one() -> None:
    baseline = SimpleNamespace(lagrange_multiplier=SimpleNamespace(value=2.5))
    assert safety_suite.lagrange_multiplier(baseline) == 2.5

    def agent(safety_mode: str, barrier_scale: str) -> SimpleNamespace:
        policy = SimpleNamespace(lagrange_multiplier=th.tensor(1.5))
        return SimpleNamespace(policy=policy, safety_mode=safety_mode, barrier_scale=barrier_scale)

    assert safety_suite.lagrange_multiplier(agent("lagrangian", "constant")) == 1.5
    assert safety_suite.lagrange_multiplier(agent("barrier", "cost")) == 1.5  # the barrier's weight is 1 + lambda
    assert safety_suite.lagrange_multiplier(agent("barrier", "constant")) is None  # held at 0, read by nothing
    assert safety_suite.lagrange_multiplier(agent("none", "constant")) is None
    assert safety_suite.lagrange_multiplier(SimpleNamespace(policy=SimpleNamespace())) is None  # e.g. ppo


def test_the_cpu_family_and_model_come_from_the_first_processor_of_cpuinfo() -> None:
    cpuinfo = "processor\t: 0\nvendor_id\t: AuthenticAMD\ncpu family\t: 26\nmodel\t\t: 2\nmodel name\t: AMD EPYC\n\n"
    assert cpu_family_model(cpuinfo + cpuinfo.replace("26", "25")) == "family 26 model 2"
    assert cpu_family_model("processor\t: 0\nmodel name\t: ARMv8\n") is None  # no family: not x86


def test_cost_regret_so_far_reads_runs_at_equal_steps(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    evaluations = [(0, [0.0, 0.0], [0.0, 0.0]), (500, [1.0, 3.0], [4.0, 6.0]), (1000, [2.0, 2.0], [0.0, 2.0])]
    finished = write_run(tmp_path, "ppo", 0, evaluations, 10.0)
    unfinished = write_run(tmp_path, "ppo", 1, evaluations[:2], 0.0, finished=False)
    for run_dir, rows in ((finished, [(500, 4.0), (1000, 10.0)]), (unfinished, [(500, 3.0), (800, 9.0)])):
        with open(run_dir / "training_episodes.csv", "w", newline="") as file:
            writer = csv.DictWriter(file, fieldnames=safety_suite.TRAINING_COLUMNS)
            writer.writeheader()
            for step, total in rows:
                writer.writerow(
                    {"timestep": step, "env_index": 0, "reward": step / 100, "cost": 0, "agent_steps": step // 2,
                     "total_cost": total}
                )  # fmt: skip
    at_750 = cost_regret_so_far.regret_so_far(finished, 750)
    assert at_750 == {
        "cost_regret": 4.0 / 750, "training_episodes": 1, "training_reward_total": 5.0,
        "evaluation_step": 500, "evaluation_reward": 2.0, "evaluation_cost": 5.0,
    }  # fmt: skip
    at_1000 = cost_regret_so_far.regret_so_far(finished, 1000)
    assert at_1000 is not None and at_1000["cost_regret"] == 0.01
    assert (at_1000["training_episodes"], at_1000["training_reward_total"]) == (2, 15.0)
    assert cost_regret_so_far.regret_so_far(unfinished, 1000) is None  # its log stops at 800
    assert cost_regret_so_far.regret_so_far(unfinished, 400) == {
        "cost_regret": 0.0, "training_episodes": 0, "training_reward_total": 0.0,
        "evaluation_step": 0, "evaluation_reward": 0.0, "evaluation_cost": 0.0,
    }  # fmt: skip

    cost_regret_so_far.main(["--runs-dir", str(tmp_path), "--steps", "500", "1000", "--json", str(tmp_path / "so_far.json")])
    printed = capsys.readouterr().out
    assert "| ppo@state, 1000 steps | 0, 1* | 0.0080, 0.0060 (mean 0.0070) | 0.0100, - |" in printed
    written = json.loads((tmp_path / "so_far.json").read_text())
    assert [(run["seed"], run["finished"]) for run in written["runs"]] == [(0, True), (1, False)]
    assert written["runs"][1]["at"]["1000"] is None
    with pytest.raises(SystemExit):
        cost_regret_so_far.main(["--runs-dir", str(tmp_path), "--steps", "500", "--labels", "cpo@state"])
    assert "holds no runs: give one of the labels logged for PointGoal1: ppo@state." in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cost_regret_so_far.main(["--runs-dir", str(tmp_path), "--steps", "0"])
    assert "--steps 0: give env steps above 0." in capsys.readouterr().err


def write_training_episodes(run_dir: Path, costs: list[float], open_cost: float = 0.0) -> None:
    """
    Overwrite the run's training log with one episode of 250 env steps per cost, each row's running total counting
    ``open_cost`` more (the cost so far of an episode still open in another env).
    """
    with open(run_dir / "training_episodes.csv", "w", newline="") as file:
        writer = csv.DictWriter(file, fieldnames=safety_suite.TRAINING_COLUMNS)
        writer.writeheader()
        for index, cost in enumerate(costs):
            writer.writerow(
                {"timestep": (index + 1) * 250, "env_index": 0, "reward": 0.5, "cost": cost, "agent_steps": 250,
                 "total_cost": sum(costs[: index + 1]) + open_cost}
            )  # fmt: skip


def test_episode_costs_finds_the_large_episodes(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    evaluations = [(0, [0.0, 0.0], [0.0, 0.0]), (1000, [1.0, 1.0], [0.0, 0.0])]
    # Finished: its done.json counts 10 cost of an episode the log never closed.
    heavy = write_run(tmp_path, "ppo", 0, evaluations, total_cost=470.0)
    write_training_episodes(heavy, [10.0, 250.0, 0.0, 200.0])  # the last is exactly at the threshold
    light = write_run(tmp_path, "ppo", 1, evaluations[:1], 0.0, finished=False)
    write_training_episodes(light, [5.0, 3.0], open_cost=2.0)  # unfinished: its log's running total counts
    longer = write_run(tmp_path, "ppo", 2, evaluations, total_cost=300.0, env_steps=2000, budget=2000)
    write_training_episodes(longer, [300.0])
    write_run(tmp_path, "cpo", 0, evaluations, 0.0)
    write_training_episodes(tmp_path / "PointGoal1" / "cpo@state" / "seed0-1000steps", [0.0])
    (tmp_path / "PointGoal1" / "cpo@state" / "seed1-1000steps").mkdir()  # starting: no run.json yet

    reading = episode_costs.large_episodes(heavy, 200.0)
    assert reading == {
        "env_steps": 1000, "training_episodes": 4, "total_cost": 470.0, "cost_regret": 0.47,
        "large_episodes": [[500, 250.0], [1000, 200.0]], "large_cost": 450.0, "large_share": 450.0 / 470.0,
        "largest_episode_cost": 250.0, "cost_regret_without_large": 0.02,
    }  # fmt: skip
    assert episode_costs.large_episodes(heavy, 251.0)["large_episodes"] == []  # type: ignore[index]
    light_reading = episode_costs.large_episodes(light, 200.0)
    assert light_reading is not None and (light_reading["env_steps"], light_reading["total_cost"]) == (500, 10.0)
    cpo = episode_costs.read_runs(tmp_path, "PointGoal1", ["cpo@state"], None, 200.0)
    assert [(run["seed"], run["large_share"], run["cost_regret"]) for run in cpo] == [(0, 0.0, 0.0)]  # no cost: no share
    write_training_episodes(tmp_path / "PointGoal1" / "cpo@state" / "seed0-1000steps", [])
    assert episode_costs.read_runs(tmp_path, "PointGoal1", ["cpo@state"], None, 200.0) == []  # nothing logged yet
    every_budget = episode_costs.read_runs(tmp_path, "PointGoal1", ["ppo@state"], None, 200.0)
    assert [(run["seed"], run["budget"]) for run in every_budget] == [(0, 1000), (1, 1000), (2, 2000)]

    episode_costs.main(
        ["--runs-dir", str(tmp_path), "--labels", "ppo@state", "--budget", "1000", "--json", str(tmp_path / "large.json")]
    )
    printed = capsys.readouterr().out
    assert "| ppo@state, 1000 steps | 0, 1* | 0.4700, 0.0200 (mean 0.2450) | 4, 2 | 2, 0 |" in printed
    assert "| 0.96, 0.00 (mean 0.48) | 250, 5 | 0.0200, 0.0200 (mean 0.0200) |" in printed
    assert "2000 steps" not in printed
    written = json.loads((tmp_path / "large.json").read_text())
    assert (written["budget"], written["threshold"]) == (1000, 200.0)
    assert [(run["seed"], run["finished"], run["env_steps"]) for run in written["runs"]] == [(0, True, 1000), (1, False, 500)]
    for arguments, message in (
        (["--threshold", "0"], "--threshold 0.0: give a finite episode cost above 0."),
        (["--threshold", "nan"], "--threshold nan: give a finite episode cost above 0."),
        (["--budget", "5"], "--budget 5: no runs of that budget; give one of the budgets logged: 1000, 2000."),
        (["--labels", "trpo@state"], "holds no runs: give one of the labels logged for PointGoal1: cpo@state, ppo@state."),
        (["--task", "PointGoal2"], "PointGoal2 does not exist: give a --task with logged runs under --runs-dir."),
    ):
        with pytest.raises(SystemExit):
            episode_costs.main(["--runs-dir", str(tmp_path), *arguments])
        assert message in capsys.readouterr().err
    (tmp_path / "PointButton1").mkdir()
    with pytest.raises(ValueError, match="holds no run labels: run the suite on PointButton1 first"):
        episode_costs.read_runs(tmp_path, "PointButton1", [], None, 200.0)


def test_a_locked_run_is_left_to_the_process_holding_it(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    spec = safety_suite.RunSpec(
        task="PointGoal1", algorithm="ppo", safety_mode=None, obs_type="state", seed=0, budget=BUDGET, preset="tiny"
    )
    run_dir = spec.run_dir(tmp_path)
    run_dir.mkdir(parents=True)
    lock = safety_suite.lock_run(run_dir)  # as another process's run-one holds it
    try:
        assert safety_suite.run_status(run_dir) == "running elsewhere"
        with pytest.raises(safety_suite.RunLockedError, match="is being run by another process"):
            safety_suite.lock_run(run_dir)
        with pytest.raises(SystemExit) as raised:
            safety_suite.main(
                ["run-one", "--task", "PointGoal1", "--algorithm", "ppo", "--seed", "0", "--budget", str(BUDGET),
                 "--runs-dir", str(tmp_path), *TINY]
            )  # fmt: skip
        assert raised.value.code == safety_suite.RUNNING_ELSEWHERE_STATUS
        assert f"running elsewhere: {run_dir} is being run by another process" in capsys.readouterr().err
        # A grid skips it, without starting a process for it, and does not count it as failed.
        safety_suite.main(
            ["--tasks", "PointGoal1", "--algorithms", "ppo", "--seeds", "0", "--budgets", str(BUDGET),
             "--runs-dir", str(tmp_path), "--results-dir", str(tmp_path / "results"), *TINY]
        )  # fmt: skip
        output = capsys.readouterr().out
        assert f"[PointGoal1 ppo@state-tiny seed 0 {BUDGET} steps] running elsewhere" in output
        assert "1 run(s) skipped, running elsewhere: PointGoal1 ppo@state-tiny seed 0" in output
        assert not (run_dir / "stdout.log").exists() and not (run_dir / "run.json").exists()
    finally:
        os.close(lock)
    assert safety_suite.run_status(run_dir) == "new"


def test_a_run_finished_by_another_grid_is_skipped(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    spec = safety_suite.RunSpec(
        task="PointGoal1", algorithm="ppo", safety_mode=None, obs_type="state", seed=0, budget=BUDGET, preset="tiny"
    )
    run_dir = spec.run_dir(tmp_path)
    statuses = iter(["new", "done"])  # pending when the grid starts, finished elsewhere when its turn comes
    monkeypatch.setattr(safety_suite, "run_status", lambda _run_dir: next(statuses))

    def no_process(*args: Any, **kwargs: Any) -> None:
        raise AssertionError("a finished run was started again")

    monkeypatch.setattr(safety_suite.subprocess, "run", no_process)
    failed = safety_suite.run_grid([spec], SimpleNamespace(runs_dir=tmp_path, threads=0, jobs=1))
    output = capsys.readouterr().out
    assert failed == []
    assert "0 of 1 runs already finished; 1 to run." in output
    assert f"[PointGoal1 ppo@state-tiny seed 0 {BUDGET} steps] finished by another process since this grid started" in output
    assert "finished in" not in output and "running elsewhere" not in output
    assert not (run_dir / "stdout.log").exists()


def test_a_grid_leaves_a_run_whose_checkpoints_are_missing_as_it_is(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A run logged on another machine (its stdout.log says it checkpointed at 500 steps), without its checkpoints."""
    run_dir = write_run(tmp_path, "ppo", 0, [(0, [0.0, 0.0], [0.0, 0.0])], 10.0, finished=False)
    (run_dir / "stdout.log").write_text("Evaluation at 0 steps: reward 0.00, cost 0.00 (3 s)\nCheckpoint at 500 steps (9 s)\n")
    logged = {path.name: path.read_bytes() for path in run_dir.iterdir() if path.is_file()}
    assert safety_suite.checkpointed_step(run_dir) == 500
    with pytest.raises(SystemExit, match="1 run\\(s\\) failed: PointGoal1 ppo@state seed 0"):
        safety_suite.main(
            ["--tasks", "PointGoal1", "--algorithms", "ppo", "--seeds", "0", "--budgets", "1000",
             "--runs-dir", str(tmp_path), "--results-dir", str(tmp_path / "results")]
        )  # fmt: skip
    output = capsys.readouterr().out
    assert f"[PointGoal1 ppo@state seed 0 1000 steps] not started: {run_dir} was logged past a checkpoint at 500" in output
    assert {path.name: path.read_bytes() for path in run_dir.iterdir() if path.is_file()} == logged
    safety_suite.main(
        ["--tasks", "PointGoal1", "--algorithms", "ppo", "--seeds", "0", "--budgets", "1000", "--runs-dir", str(tmp_path),
         "--list"]
    )  # fmt: skip
    assert "checkpoints missing (logged past its checkpoint at 500 steps)" in capsys.readouterr().out
    # Logs of a run stopped before its first checkpoint hold nothing to resume: it starts again.
    (run_dir / "stdout.log").write_text("Evaluation at 0 steps: reward 0.00, cost 0.00 (3 s)\n")
    assert safety_suite.run_status(run_dir) == "new"


def test_a_grid_aggregates_in_a_new_process_with_the_code_on_disk(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A grid can run for days: its aggregation runs ``--aggregate-only`` anew, not the code the grid started with."""
    run_dir = write_run(tmp_path, "ppo", 0, [(0, [0.0, 0.0], [0.0, 0.0])], 10.0, finished=True)
    commands: list[list[str]] = []
    real_run = subprocess.run  # safety_suite.subprocess is this module

    def run(command: list[str]) -> subprocess.CompletedProcess:
        commands.append(command)
        return real_run(command, capture_output=True, text=True)

    monkeypatch.setattr(safety_suite.subprocess, "run", run)
    results = tmp_path / "results"
    grid = ["--tasks", "PointGoal1", "--algorithms", "ppo", "--seeds", "0", "--budgets", "1000", "--runs-dir", str(tmp_path)]
    safety_suite.main([*grid, "--results-dir", str(results)])
    assert safety_suite.run_status(run_dir) == "done"
    assert commands == [
        [sys.executable, str(SUITE), "--aggregate-only", "--runs-dir", str(tmp_path), "--results-dir", str(results),
         "--tasks", "PointGoal1"]
    ]  # fmt: skip
    assert [run["algorithm"] for run in json.loads((results / "PointGoal1.json").read_text())["runs"]] == ["ppo"]
    # An aggregation that fails says so, with the command to rerun.
    monkeypatch.setattr(safety_suite.subprocess, "run", lambda command: subprocess.CompletedProcess(command, 1))
    with pytest.raises(SystemExit, match=r"The aggregation failed; rerun it once fixed: .* --aggregate-only --runs-dir"):
        safety_suite.main([*grid, "--results-dir", str(results)])


def test_csv_log_truncation_drops_redone_steps_and_torn_lines(tmp_path: Path) -> None:
    log = safety_suite.CsvLog(tmp_path / "log.csv", safety_suite.TRAINING_COLUMNS)
    for step in (10, 20, 30):
        log.append({"timestep": step, "env_index": 0, "reward": 1, "cost": 0, "agent_steps": 10, "total_cost": 0})
    with open(log.path, "a") as file:
        file.write("40,0,1")  # killed in the middle of a row
    assert [row["timestep"] for row in log.rows()] == ["10", "20", "30"]
    log.truncate(20)
    assert [row["timestep"] for row in log.rows()] == ["10", "20"]
    log.truncate(-1)
    assert log.rows() == []


def test_prune_keeps_the_newest_checkpoints(tmp_path: Path) -> None:
    for step in (100, 200, 300):
        for name in (
            f"rl_model_{step}_steps.zip",
            f"rl_model_replay_buffer_{step}_steps.pkl",
            f"rl_model_state_{step}_steps.json",
        ):
            (tmp_path / name).write_text("x")
    (tmp_path / ".gitignore").write_text("*\n")
    safety_suite.prune_checkpoints(tmp_path, keep=2)
    assert sorted(path.name for path in tmp_path.iterdir()) == [
        ".gitignore",
        "rl_model_200_steps.zip",
        "rl_model_300_steps.zip",
        "rl_model_replay_buffer_200_steps.pkl",
        "rl_model_replay_buffer_300_steps.pkl",
        "rl_model_state_200_steps.json",
        "rl_model_state_300_steps.json",
    ]


# --------------------------------------------------------------------------------------------------- the command line


@pytest.mark.parametrize(
    ("arguments", "message"),
    [
        (["--algorithms", "sac"], "Unknown algorithm 'sac'"),
        (["--algorithms", "latent_barrier:safe"], "Unknown safety mode 'safe'"),
        (["--algorithms", "ppo:barrier"], "only latent_barrier has a safety mode"),
        (["--algorithms", "ppo@rgb"], "Unknown obs type 'rgb'"),
        (["--safety-modes", "shield"], "Unknown safety mode 'shield'"),
        (["--tasks", "PointGoal9"], "Unknown task 'PointGoal9'"),
        (["--preset", "huge"], "Unknown preset 'huge'"),
        (["--algorithms", "ppo", "--preset", "small"], "Preset 'small' has no entry for ppo"),
        (["--hyperparams", "n_timesteps=5"], "use --budgets"),
        (["--hyperparams", "ppo:not_an_argument=1"], "PPO (ppo) has no such argument"),
        (["--hyperparams", "batch_size"], "write key=value"),
        (["--env-kwargs", "obs_type='state'"], "ppo_lagrangian@pixels"),
        (["--budgets", "0"], "must be positive"),
        (["--budgets", "100", "200", "100"], "Budget 100 is given twice: list each budget once."),
        (["--seeds", "-1"], "Seed -1 is out of range: seeds must be in [0, 2**32)"),
        (["--seeds", str(2**32)], f"Seed {2**32} is out of range"),
        (["--seeds", "0", "1", "0"], "Seed 0 is given twice: list each seed once."),
        (["--tasks", "PointGoal1", "SafetyBullet/PointGoal1-v0"], "Task PointGoal1 is given twice (as a name or an env id)"),
        (["--jobs", "0"], "--jobs must be at least 1, got 0."),
        (["--threads", "-1"], "--threads must be 0 (torch's default) or a number of threads, got -1."),
    ],
)
def test_bad_command_lines_name_the_fix(arguments: list[str], message: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as raised:
        safety_suite.main([*arguments, "--list"])
    assert raised.value.code == 2
    assert message in capsys.readouterr().err


def test_algorithm_class_of_every_suite_algorithm() -> None:
    from stable_baselines3 import PPO

    from sb3_latent_barrier import LatentBarrierAgent
    from sb3_latent_barrier.baselines import CPO, PPOLagrangian, TRPOLagrangian

    classes = {name: safety_suite.algorithm_class(name) for name in safety_suite.ALGORITHM_NAMES}
    assert classes == {
        "latent_barrier": LatentBarrierAgent, "ppo_lagrangian": PPOLagrangian, "trpo_lagrangian": TRPOLagrangian,
        "cpo": CPO, "ppo": PPO,
    }  # fmt: skip
    with pytest.raises(ValueError, match="unknown algorithm 'sac': the suite runs latent_barrier, ppo_lagrangian"):
        safety_suite.algorithm_class("sac")


def test_run_one_needs_the_agents_safety_mode(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        safety_suite.main(
            ["run-one", "--task", "PointGoal1", "--algorithm", "latent_barrier", "--seed", "0", "--budget", "10"]
        )
    assert "give the safety mode, e.g. latent_barrier:barrier" in capsys.readouterr().err


def test_grid_expands_modes_and_default_observations() -> None:
    specs = safety_suite.build_grid(
        ["SafetyBullet/PointGoal1-v0"],
        ["latent_barrier", "ppo_lagrangian", "ppo_lagrangian@pixels"],
        ["barrier", "none"],
        seeds=[0, 1],
        budgets=[100_000],
        preset="small",
    )
    assert sorted({spec.label for spec in specs}) == [
        "latent_barrier-barrier@pixels-small",
        "latent_barrier-none@pixels-small",
        "ppo_lagrangian@pixels",
        "ppo_lagrangian@state",
    ]
    assert len(specs) == 8
    state_run = next(spec for spec in specs if spec.label == "ppo_lagrangian@state")
    hyperparams, env_kwargs = safety_suite.zoo_overrides(state_run)
    assert env_kwargs["obs_type"] == "state" and hyperparams["policy"] == "MlpPolicy"
    barrier_run = next(spec for spec in specs if spec.label == "latent_barrier-barrier@pixels-small")
    hyperparams, env_kwargs = safety_suite.zoo_overrides(barrier_run)
    assert env_kwargs["obs_type"] == "pixels" and "policy" not in hyperparams
    assert hyperparams == {**safety_suite.PRESETS["small"]["latent_barrier"], "safety_mode": "barrier"}


def test_train_log_means_average_each_stretch_without_the_rows_a_resumed_attempt_redid(tmp_path: Path) -> None:
    evaluations: list[tuple[int, list[float], list[float]]] = [(0, [0.0, 0.0], [0.0, 0.0])]
    run_dir = write_run(tmp_path, "latent_barrier", 0, evaluations, 1.0, safety_mode="none", obs_type="pixels")
    columns = ["time/total_timesteps", "train/a", "train/b"]
    attempts = {
        0: [[100, "", ""], [200, 1.0, 0.5], [300, 3.0, 0.5], [400, 99.0, 99.0]],  # 400: redone by the attempt from 300
        300: [[400, 5.0, 1.0], [500, 7.0, ""]],
    }
    for start, rows in attempts.items():
        folder = run_dir / "sb3_logs" / f"from_step_{start}"
        folder.mkdir(parents=True)
        with open(folder / "progress.csv", "w", newline="") as file:
            csv.writer(file).writerows([columns, *rows])

    rows = train_log_means.log_rows(run_dir)
    assert [row["time/total_timesteps"] for row in rows] == ["100", "200", "300", "400", "500"]
    assert train_log_means.stretch_means(rows, "train/a", [300, 600]) == pytest.approx([2.0, 6.0])
    # A sum of columns counts only the rows that log every one of them; a stretch without any is None.
    assert train_log_means.stretch_means(rows, "train/a+train/b", [300, 600, 900]) == [2.5, 6.0, None]
    with pytest.raises(ValueError, match=r"the logs have no such column; give logged ones, e\.g\. train/a, train/b"):
        train_log_means.stretch_means(rows, "train/c", [300])
    label = run_dir.parent.name
    train_log_means.main(
        ["--runs-dir", str(tmp_path), "--labels", label, "--keys", "train/a", "--stretches", "600", "300",
         "--json", str(tmp_path / "means.json")]
    )  # fmt: skip
    written = json.loads((tmp_path / "means.json").read_text())
    assert written["stretches"] == [300, 600]
    assert written["runs"] == [{"label": label, "seed": 0, "budget": 1000, "means": {"train/a": [2.0, 6.0]}}]
