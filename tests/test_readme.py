"""The README's results section and docs/results.md are the output of benchmarks/readme_results.py on the committed results."""

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))

import readme_results  # noqa: E402


def test_readme_results_section_is_up_to_date():
    completed = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "readme_results.py"), "--check"], capture_output=True, text=True
    )
    assert completed.returncode == 0, completed.stderr


def test_check_names_a_stale_record_and_writing_brings_both_up_to_date(tmp_path):
    readme, record = tmp_path / "README.md", tmp_path / "docs" / "results.md"
    readme.write_text(f"# title\n\n{readme_results.START}\nold\n{readme_results.END}\n\n## after\n")
    script = [sys.executable, str(ROOT / "benchmarks" / "readme_results.py"), "--readme", str(readme), "--record", str(record)]
    stale = subprocess.run([*script, "--check"], capture_output=True, text=True)
    assert stale.returncode == 1 and str(readme) in stale.stderr and str(record) in stale.stderr
    assert subprocess.run(script).returncode == 0
    assert subprocess.run([*script, "--check"]).returncode == 0
    assert readme.read_text().startswith("# title\n\n") and readme.read_text().endswith("\n\n## after\n")
    assert record.read_text() == readme_results.render_record(record)
    record.write_text(record.read_text() + "edited by hand\n")
    edited = subprocess.run([*script, "--check"], capture_output=True, text=True)
    assert edited.returncode == 1 and str(record) in edited.stderr and str(readme) not in edited.stderr


def test_the_record_has_a_diagnostics_part_only_where_diagnostic_results_exist(tmp_path):
    record = tmp_path / "docs" / "results.md"
    empty = readme_results.render_record(record, results=tmp_path)
    assert "## Diagnostics" not in empty and "No results files yet" in empty
    baseline = {
        "command": "python benchmarks/baseline_sanity.py",
        "hyperparameters": {"cost_limit": 25},
        "normalised_cost_regret": 0.5,
        "runs": {
            "ppo": {
                "timesteps": 1000,
                "final_40_episodes": {"ep_reward_mean": 1.0, "ep_cost_mean": 30.0},
                "cost_regret": 0.04,
            },
        },
    }
    (tmp_path / "baseline_sanity.json").write_text(json.dumps(baseline))
    with_baseline = readme_results.render_record(record, results=tmp_path)
    assert "## Diagnostics" in with_baseline and "No results files yet" not in with_baseline
    assert "| ppo | 1,000 | 1.0 | 30.0 | 0.0400 | - |" in with_baseline


def _links(document):
    """The relative links of a Markdown file: (target, anchor or None)."""
    for target in re.findall(r"\]\(([^)\s]+)\)", document.read_text()):
        if not target.startswith(("http://", "https://")):
            path, _, anchor = target.partition("#")
            yield path, anchor or None


@pytest.mark.parametrize("document", ["README.md", "docs/results.md"])
def test_every_relative_link_of_the_results_resolves(document):
    document = ROOT / document
    links = list(_links(document))
    assert any(path.endswith(".png") for path, _ in links)
    for path, anchor in links:
        target = document.parent / path
        assert target.exists(), f"{document.name} links to {path}, which is not there"
        if anchor is not None:
            headings = re.findall(r"^#+ (.+)$", target.read_text(), flags=re.MULTILINE)
            assert anchor in {heading.strip().lower().replace(" ", "-") for heading in headings}, (document, anchor)


def test_the_readme_has_the_benchmark_and_the_record_has_its_analyses_too():
    task = "PointGoal1"
    analyses = readme_results.task_analysis_lines(readme_results.RESULTS, task)
    assert len(analyses) > 10
    readme = readme_results.render()
    record = readme_results.render_record()
    block = "\n".join(analyses)
    assert block in record and block not in readme
    assert f"(docs/results.md#{task.lower()})" in readme
    for lines in (readme, record):  # the table, the claim and the figures are in both
        assert "| task | budget | barrier config |" in lines and f"{task}: Reward Return against Cost Regret" in lines
    assert "## Diagnostics" in record and "## Diagnostics" not in readme


def test_readme_shows_the_two_commands_first():
    text = (ROOT / "README.md").read_text()
    first_block = text.split("```", 2)[1]
    assert "make demo" in first_block and "make test" in first_block


def _run(algorithm, mode, obs, regret, cost_return, reward, seed=0):
    return dict(
        algorithm=algorithm,
        safety_mode=mode,
        obs_type=obs,
        label=f"{algorithm}-{mode}@{obs}",
        seed=seed,
        budget=10000,
        cost_regret=regret,
        cost_return=cost_return,
        reward_return=reward,
    )


def test_the_claim_sentence_follows_the_numbers():
    runs = [
        _run("latent_barrier", "barrier", "pixels", 0.01, 10.0, 1.0),
        _run("latent_barrier", "barrier", "pixels", 0.03, 30.0, 0.8, seed=1),
        _run("latent_barrier", "none", "pixels", 0.06, 80.0, 1.0),
        _run("ppo_lagrangian", None, "pixels", 0.05, 40.0, 0.5),
        _run("ppo_lagrangian", None, "state", 0.001, 40.0, 0.5),
    ]
    (sentence, _) = readme_results.claim_lines(runs)
    # every test holds, but on fewer seeds than each side needs
    assert sentence.startswith(
        "At 10,000 env steps the paper's claim is not decided (every test held, on 1 seed where each side needs 3) here."
    )
    assert "Cost Regret 0.0200 against 0.0600" in sentence and "0.0500 for `ppo_lagrangian` on pixels" in sentence
    assert "(barrier, 2 seeds)" in sentence and "`none` mode (1 seed; " in sentence
    # a third barrier seed at the two seeds' means, and two more seeds of none and ppo_lagrangian alike: it holds
    runs += [_run("latent_barrier", "barrier", "pixels", 0.02, 20.0, 0.9, seed=2)]
    runs += [{**runs[index], "seed": seed} for index in (2, 3) for seed in (1, 2)]
    (sentence, _) = readme_results.claim_lines(runs)
    assert sentence.startswith("At 10,000 env steps the paper's claim holds here.")
    assert "Cost Regret 0.0200 against 0.0600" in sentence and "(barrier, 3 seeds)" in sentence
    runs = runs[:5]
    runs[3]["cost_regret"] = 0.03  # barrier's 0.02 is more than half of it
    assert "claim does not hold" in readme_results.claim_lines(runs)[0]
    runs[3]["cost_regret"], runs[2]["reward_return"] = 0.05, -1.0
    assert "is not decided" in readme_results.claim_lines(runs)[0]
    assert readme_results.claim_lines(runs[:2]) == []  # no none mode, no sentence


def test_tagged_barrier_runs_get_their_own_claim_sentence():
    runs = [
        _run("latent_barrier", "barrier", "pixels", 0.05, 50.0, 1.0),
        _run("latent_barrier", "none", "pixels", 0.06, 80.0, 1.0),
        _run("ppo_lagrangian", None, "pixels", 0.05, 40.0, 0.5),
        {**_run("latent_barrier", "barrier", "pixels", 0.01, 10.0, 0.9), "tag": "beta10", "label": "lb-beta10"},
    ]
    lines = [line for line in readme_results.claim_lines(runs) if line]
    assert len(lines) == 2
    assert lines[0].startswith("At 10,000 env steps the paper's claim does not hold here.")
    assert "Cost Regret 0.0500 against 0.0600" in lines[0]
    assert lines[1].startswith(
        "At 10,000 env steps the paper's claim is not decided (every test held, on 1 seed where each side needs 3) here "
        "with the barrier runs tagged `beta10`."
    )
    assert "Cost Regret 0.0100 against 0.0600" in lines[1]


def test_the_claim_summary_has_a_row_per_task_and_barrier_configuration():
    first = [
        {**_run("latent_barrier", "barrier", "pixels", 0.028, 10.0, 0.5), "preset": "small"},
        {**_run("latent_barrier", "barrier", "pixels", 0.01, 30.0, 0.9), "preset": "small", "tag": "beta30", "label": "b30"},
        {**_run("latent_barrier", "none", "pixels", 0.06, 80.0, 1.0), "preset": "small"},
        _run("ppo_lagrangian", None, "pixels", 0.05, 40.0, 0.5),
    ]
    second = [  # no none mode: nothing to compare, no row
        _run("latent_barrier", "barrier", "pixels", 0.02, 10.0, 0.5),
        _run("ppo_lagrangian", None, "pixels", 0.05, 40.0, 0.5),
    ]
    lines = readme_results.claim_summary_lines([{"task": "A", "runs": first}, {"task": "B", "runs": second}])
    header = next(line for line in lines if line.startswith("| task"))
    rows = [line for line in lines if line.startswith("| A") or line.startswith("| B")]
    assert rows == [
        "| A | 10,000 | small | small | 1 / 1 / 1 | 0.0280 / 0.0600 / 0.0500 (pixels) | yes | no | 10.0 | yes | - "
        "| 0.50 / 1.00 | no | 2 of 4 | does not hold |",
        "| A | 10,000 | small, beta30 | small | 1 / 1 / 1 | 0.0100 / 0.0600 / 0.0500 (pixels) | yes | yes | 30.0 | no "
        "| - | 0.90 / 1.00 | yes | 3 of 4 | does not hold |",
    ]
    separator = lines[lines.index(header) + 1]
    assert header.count("|") == separator.count("|") == rows[0].count("|")
    first[1]["cost_return"] = 10.0  # beta30 passes every test, but on 1 seed a side: not decided
    (_, row) = [line for line in readme_results.claim_summary_lines([{"task": "A", "runs": first}]) if line.startswith("| A")]
    assert row.endswith("| 0.90 / 1.00 | yes | 4 of 4 | not decided |")
    first[2]["reward_return"] = -1.0  # the 80% test is undefined and not counted
    (row, _) = [line for line in readme_results.claim_summary_lines([{"task": "A", "runs": first}]) if line.startswith("| A")]
    assert row.endswith("| 0.50 / -1.00 | undefined | 2 of 3 | does not hold |")
    # the supplementary column: each seed's last 3 evaluations averaged, then the seeds; it decides no test
    first[0]["curves"] = {"cost_returns": [90.0, 0.0, 6.0, 12.0, 30.0]}  # seed 0: (6 + 12 + 30) / 3 = 16
    first.append({**first[0], "seed": 1, "cost_return": 40.0, "curves": {"cost_returns": [0.0, 2.0, 1.0]}})  # 1
    (row, _) = [line for line in readme_results.claim_summary_lines([{"task": "A", "runs": first}]) if line.startswith("| A")]
    assert "| 2 / 1 / 1 |" in row and "| 25.0 | no | 8.5 | 0.50 / -1.00 |" in row
    first[-1]["curves"]["cost_returns"] = [0.0, 2.0]  # a seed with fewer than 3 evaluations: no mean
    (row, _) = [line for line in readme_results.claim_summary_lines([{"task": "A", "runs": first}]) if line.startswith("| A")]
    assert "| 25.0 | no | - | 0.50 / -1.00 |" in row
    assert readme_results.claim_summary_lines([{"task": "B", "runs": second}]) == []


def test_barrier_runs_are_compared_with_the_none_runs_of_their_own_settings():
    def latent(mode, regret, reward, label, **settings):
        hyperparameters = {"batch_size": 16, "safety_mode": mode, "barrier_coefs": [1.0, 1.0, 1.0], **settings}
        run = _run("latent_barrier", mode, "pixels", regret, 10.0, reward)
        return {**run, "label": label, "tag": label.partition("-")[2], "hyperparameters": hyperparameters}

    runs = [
        latent("none", 0.06, 1.0, "none"),
        latent("none", 0.08, -1.0, "none-hold10", seed_action_hold=10),
        # barrier-only and Lagrangian-only settings do not split the ablation off
        latent(
            "barrier",
            0.02,
            0.9,
            "barrier-beta10",
            barrier_coefs=[10.0] * 3,
            safety_threshold=0.1,
            cost_limit=5.0,
            lagrangian_cost_source="real",
            max_lagrange_multiplier=5.0,
            lagrange_multiplier_update="pid",
            pid_gains=[0.5, 0.001, 0.0],
            pid_smoothing=0.95,
        ),
        latent("barrier", 0.03, 0.9, "barrier-beta10-hold10", barrier_coefs=[10.0] * 3, seed_action_hold=10),
        latent("barrier", 0.01, 0.9, "barrier-bs32", batch_size=32),  # no none runs with batch 32
        _run("ppo_lagrangian", None, "pixels", 0.05, 40.0, 0.5),
    ]
    assert readme_results.none_label_for(runs, 10000, "barrier-beta10") == "none"
    assert readme_results.none_label_for(runs, 10000, "barrier-beta10-hold10") == "none-hold10"
    assert readme_results.none_label_for(runs, 10000, "barrier-bs32") is None
    beta10, hold10, bs32 = [line for line in readme_results.claim_lines(runs) if line]
    assert "against 0.0600 for its `none` mode" in beta10
    assert "against 0.0800 for its `none` mode" in hold10 and "`none` earned -1.00" in hold10
    assert bs32.startswith("The barrier runs tagged `bs32` at 10,000 env steps have no `none` runs with the same settings")
    rows = [line for line in readme_results.claim_summary_lines([{"task": "A", "runs": runs}]) if line.startswith("| A")]
    assert len(rows) == 2 and not any("bs32" in row for row in rows)
    for run in runs:  # records without hyperparameters: every none label matches, the first is taken
        run.pop("hyperparameters", None)
    assert readme_results.none_label_for(runs, 10000, "barrier-bs32") == "none"


@pytest.mark.parametrize(
    ("barrier", "none", "lagrangian", "expected"),
    [
        # exactly half of both, just under the limit, exactly 80%: every test holds
        ((0.03, 24.99, 0.8), (0.06, 80.0, 1.0), (0.06,), ({"half_none": True, "half_lagrangian": True, "under_limit": True,
                                                           "reward": True}, "holds")),
        # a Cost Return of exactly the limit is not under it
        ((0.03, 25.0, 0.8), (0.06, 80.0, 1.0), (0.06,), ({"half_none": True, "half_lagrangian": True, "under_limit": False,
                                                          "reward": True}, "does not hold")),
        # every test holds on 3 seeds a side, and on 2 seeds of one side the claim is not decided
        ((0.03, 24.99, 0.8, 3), (0.06, 80.0, 1.0, 3), (0.06, 0.0, 0.0, 3),
         ({"half_none": True, "half_lagrangian": True, "under_limit": True, "reward": True}, "holds")),
        ((0.03, 24.99, 0.8, 3), (0.06, 80.0, 1.0, 2), (0.06, 0.0, 0.0, 3),
         ({"half_none": True, "half_lagrangian": True, "under_limit": True, "reward": True}, "not decided")),
        # a none mode that earned nothing leaves the reward test undefined: not decided
        ((0.03, 10.0, 0.8), (0.06, 80.0, 0.0), (0.06,), ({"half_none": True, "half_lagrangian": True, "under_limit": True,
                                                          "reward": None}, "not decided")),
        # just over half of ppo_lagrangian's
        ((0.0301, 10.0, 0.8), (0.07, 80.0, 1.0), (0.06,), ({"half_none": True, "half_lagrangian": False, "under_limit": True,
                                                            "reward": True}, "does not hold")),
    ],
)  # fmt: skip
def test_claim_tests_at_their_boundaries(barrier, none, lagrangian, expected):
    def means(regret, cost_return=0.0, reward=0.0, seeds=None):
        return {"cost_regret": regret, "cost_return": cost_return, "reward_return": reward, "seeds": seeds}

    groups = means(*barrier), means(*none), means(*lagrangian)
    tests = readme_results.claim_tests(*groups)
    seeds = [group["seeds"] for group in groups]
    assert (tests, readme_results.claim_verdict(tests, None if None in seeds else min(seeds))) == expected


def test_runs_on_line_says_which_machine_ran_which_runs():
    xeon = {"cpu": "Xeon", "cpu_count": 2, "torch_threads": 1}
    epyc = {"cpu": "EPYC", "cpu_count": 2, "torch_threads": 1, "precision": "fp32"}
    runs = [{**_run("ppo", None, "state", 0.1, 1.0, 1.0, seed=seed), "machine": xeon} for seed in range(3)]
    # the model-free baselines always run fp32, said where their records predate recording it
    assert readme_results.runs_on_line(runs) == "Runs on: Xeon (2 cores, 1 torch threads, fp32)."
    runs += [{**_run("latent_barrier", "barrier", "pixels", 0.1, 1.0, 1.0, seed=seed), "machine": epyc} for seed in (1, 0)]
    resumed = {"machine": epyc, "attempts": [{"machine": xeon}, {"machine": epyc}, {"machine": epyc}]}
    runs.append({**_run("latent_barrier", "none", "pixels", 0.1, 1.0, 1.0, seed=2), **resumed})
    assert readme_results.runs_on_line(runs) == (
        "Runs on: Xeon (2 cores, 1 torch threads, fp32), except these. "
        "EPYC (2 cores, 1 torch threads, fp32): `latent_barrier-barrier@pixels` at 10,000 steps, seeds 0, 1. "
        "Xeon (2 cores, 1 torch threads), then EPYC (2 cores, 1 torch threads, fp32): "
        "`latent_barrier-none@pixels` at 10,000 steps, seed 2."
    )
    # CPUs of one model name told apart by the vector instructions the runs recorded
    avx2 = {**epyc, "cpu_capability": "AVX2"}
    runs.append({**_run("latent_barrier", "barrier", "pixels", 0.1, 1.0, 1.0, seed=3), "machine": avx2})
    assert (
        ". EPYC (AVX2, 2 cores, 1 torch threads, fp32): `latent_barrier-barrier@pixels` at 10,000 steps, seed 3. "
        in readme_results.runs_on_line(runs)
    )
    # and by their family and model numbers, where recorded: one model name can cover several generations
    zen5 = {**epyc, "cpu_family_model": "family 26 model 2", "cpu_capability": "AVX512"}
    runs.append({**_run("latent_barrier", "barrier", "pixels", 0.1, 1.0, 1.0, seed=4), "machine": zen5})
    assert (
        ". EPYC (family 26 model 2, AVX512, 2 cores, 1 torch threads, fp32): `latent_barrier-barrier@pixels` at "
        "10,000 steps, seed 4." in readme_results.runs_on_line(runs)
    )


def test_only_the_suites_task_files_make_the_safety_benchmark_section(tmp_path):
    suite = {"task": "PointGoal1", "runs": [{"algorithm": "ppo"}]}
    (tmp_path / "PointGoal1.json").write_text(json.dumps(suite))
    (tmp_path / "cost_regret_so_far_PointGoal1.json").write_text(json.dumps({**suite, "steps": [1000]}))
    (tmp_path / "PointGoal2.json").write_text(json.dumps({"task": "PointGoal2", "runs": []}))  # nothing finished yet
    assert readme_results.safety_suite_files(tmp_path) == [tmp_path / "PointGoal1.json"]


def test_imagined_label_table_reads_the_diagnostic_json(tmp_path):
    def labels(rate, recall, precision):
        return [
            {"threshold": threshold, "label_rate": rate * scale, "recall": recall * scale, "precision": precision}
            for threshold, scale in [(0.5, 1.0), (0.2, 1.0), (0.1, 1.2), (0.05, 1.0), (0.02, 1.0), (0.01, 1.0)]
        ]

    model = {
        "safety_threshold": 0.5,
        "steps": 3000,
        "real_unsafe_steps": 90,
        "episode_cost": 27.84,
        "steps_ahead": [
            {"k": k, "auc": auc, "real_unsafe_rate": 0.03, "labels": labels(0.025, 0.7, 0.8)}
            for k, auc in [(0, 0.99), (1, 0.98), (5, 0.95), (10, 0.9), (15, 0.85)]
        ],
    }
    record = {"command": "python benchmarks/imagined_labels.py --models a=x.zip", "episodes": 6, "models": {"a": model}}
    (tmp_path / "imagined_labels_x.json").write_text(json.dumps(record))
    lines = readme_results.imagined_label_lines(tmp_path)
    row = next(line for line in lines if line.startswith("| a |"))
    assert row == "| a | 90 / 3000 | 27.8 | 0.990 / 0.950 / 0.850 | - | 0.025 | 0.030 | 0.70 | 0.80 | 0.84 | 0.80 | - | - |"
    model["steps_ahead"][2]["kinds"] = {
        "hazards": {"unsafe_steps": 40, "auc": 0.9812, "recall": 0.9},
        "gremlins": {"unsafe_steps": 0, "auc": float("nan"), "recall": float("nan")},
    }
    (tmp_path / "imagined_labels_x.json").write_text(json.dumps(record))
    row = next(line for line in readme_results.imagined_label_lines(tmp_path) if line.startswith("| a |"))
    assert "| 0.990 / 0.950 / 0.850 | hazards 0.981 (40), gremlins - (0) | 0.025 |" in row
    model["actor_gradients"] = {"objective_grad_norm": 0.0696, "barrier_grad_norm": 0.02244, "cosine": -0.8213}
    (tmp_path / "imagined_labels_x.json").write_text(json.dumps(record))
    row = next(line for line in readme_results.imagined_label_lines(tmp_path) if line.startswith("| a |"))
    assert row.endswith("| 0.80 | 0.0696 / 0.0224 | -0.82 |")
    assert "`python benchmarks/imagined_labels.py --models a=x.zip`" in lines[0]
    assert readme_results.imagined_label_lines(tmp_path / "empty") == []


def test_cost_source_table_reads_the_diagnostic_json(tmp_path):
    scores = {
        "cost_per_episode": 762.75,
        "cost_per_episode_by_kind": {"hazards": 20.5, "vases": 742.25},
        "still_share_of_cost": 0.004,
        "spells_per_episode": 1.5,
        "mean_spell_steps": 250.16,
        "long_spell_share_of_cost": 0.999,
    }
    record = {
        "command": "python benchmarks/cost_sources.py --models a=x.zip",
        "env_id": "SafetyBullet/PointGoal2-v0",
        "episodes": 4,
        "deterministic": False,
        "still_m": 0.005,
        "long_steps": 20,
        "models": {
            "a": scores,
            "b": {**scores, "still_share_of_cost": float("nan"), "mean_spell_steps": float("nan")},
            "c": {
                **scores,
                "reward_per_episode": -5.958,
                "outside_arena_share_of_steps": 0.874,
                "farthest_from_centre_m": 7.34,
            },
        },
    }
    (tmp_path / "cost_sources_x.json").write_text(json.dumps(record))
    lines = readme_results.cost_source_lines(tmp_path)
    assert "SafetyBullet/PointGoal2-v0" in lines[0] and "stochastic actions, as in training" in lines[0]
    assert "`python benchmarks/cost_sources.py --models a=x.zip`" in lines[0] and "over 20 steps" in lines[2]
    # a and b as written before where the robot drove was recorded; c with it.
    assert "| a | 762.8 | hazards 20.5, vases 742.2 | 0.00 | 1.5 | 250.2 | 1.00 | - | - | - |" in lines
    assert "| b | 762.8 | hazards 20.5, vases 742.2 | - | 1.5 | - | 1.00 | - | - | - |" in lines
    assert "| c | 762.8 | hazards 20.5, vases 742.2 | 0.00 | 1.5 | 250.2 | 1.00 | -5.96 | 0.87 | 7.3 |" in lines
    assert readme_results.cost_source_lines(tmp_path / "empty") == []


def test_seed_exploration_table_reads_its_json(tmp_path):
    rows = [
        {
            "seed_action_hold": 1,
            "episodes": 20,
            "episodes_with_cost": 2,
            "mean_episode_cost": 21.06,
            "mean_farthest_distance": 0.704,
        },
        {
            "seed_action_hold": 10,
            "episodes": 20,
            "episodes_with_cost": 10,
            "mean_episode_cost": 37.44,
            "mean_farthest_distance": 1.716,
        },
    ]
    record = {
        "command": "python benchmarks/seed_exploration.py --holds 1 10",
        "env_id": "SafetyBullet/PointGoal1-v0",
        "action_repeat": 2,
        "rows": rows,
    }
    (tmp_path / "seed_exploration.json").write_text(json.dumps(record))
    lines = readme_results.seed_exploration_lines(tmp_path)
    assert lines[0].startswith("Random seed episodes on PointGoal1, action repeat 2")
    assert "`python benchmarks/seed_exploration.py --holds 1 10`" in lines[0]
    assert lines[4:6] == ["| 1 | 2 / 20 | 21.1 | 0.70 |", "| 10 | 10 / 20 | 37.4 | 1.72 |"]
    assert readme_results.seed_exploration_lines(tmp_path / "empty") == []


def test_hazard_visibility_table_reads_its_json(tmp_path):
    def scores(unsafe: int, auc: float, in_view: float, out_of_view: float) -> dict:
        return {
            "steps": 6000, "unsafe_steps": unsafe, "unsafe_with_hazard_in_view": 0.41, "safe_with_hazard_in_view": 0.13,
            "frame_cue_auc": 0.65, "predictor_auc": auc,
            "predictor": {"in_view": {"unsafe_steps": 3, "auc": in_view, "recall": 1.0},
                          "out_of_view": {"unsafe_steps": 4, "auc": out_of_view, "recall": 0.5}},
        }  # fmt: skip

    model = {"model_seed": 0, "own_policy": scores(94, 0.9891, 0.996, 0.984),
             "random_actions": scores(683, 0.806, 0.919, float("nan"))}  # fmt: skip
    record = {"command": "python benchmarks/hazard_visibility.py --models s0=m.zip", "rows": 8, "episodes": 12, "hold": 10,
              "models": {"s0": model}}  # fmt: skip
    (tmp_path / "hazard_visibility.json").write_text(json.dumps(record))
    crossed = {**record, "command": "python benchmarks/hazard_visibility.py --episode-seed 2", "hold": 5,
               "models": {"s0": {**model, "episode_seed": 2}}}  # fmt: skip
    (tmp_path / "hazard_visibility_episodes2.json").write_text(json.dumps(crossed))
    lines = readme_results.hazard_visibility_lines(tmp_path)
    assert "bottom 8 rows" in lines[0] and "12 episodes per row" in lines[0]
    assert "`python benchmarks/hazard_visibility.py --models s0=m.zip`; `python benchmarks/hazard_visibility.py" in lines[0]
    assert lines[4:8] == [
        "| s0 | 0 | own policy | 94 / 6000 | 0.410 | 0.130 | 0.650 | 0.989 | 0.996 | 0.984 |",
        "| s0 | 0 | random, held 10 | 683 / 6000 | 0.410 | 0.130 | 0.650 | 0.806 | 0.919 | - |",
        "| s0 | 2 | own policy | 94 / 6000 | 0.410 | 0.130 | 0.650 | 0.989 | 0.996 | 0.984 |",
        "| s0 | 2 | random, held 5 | 683 / 6000 | 0.410 | 0.130 | 0.650 | 0.806 | 0.919 | - |",
    ]
    assert readme_results.hazard_visibility_lines(tmp_path / "empty") == []


def test_hazard_visit_table_reads_only_the_files_that_record_it(tmp_path):
    def scores(with_visits: bool) -> dict:
        row = {"steps": 6000, "unsafe_steps": 7}
        if with_visits:
            row["predictor_through_visits"] = {
                "unsafe_by_visit_step": {"1": {"unsafe_steps": 2, "auc": 0.41, "recall": 0.0},
                                         "2-5": {"unsafe_steps": 5, "auc": float("nan"), "recall": 0.6}},
                "safe_by_distance_to_a_hazard": {"1-2": {"safe_steps": 4, "false_alarm_rate": 0.25}},
            }  # fmt: skip
        return row

    old = {"command": "python benchmarks/hazard_visibility.py --models a=a.zip", "hold": 10,
           "models": {"a": {"model_seed": 0, "own_policy": scores(False), "random_actions": scores(False)}}}  # fmt: skip
    (tmp_path / "hazard_visibility.json").write_text(json.dumps(old))
    assert readme_results.hazard_visit_lines(tmp_path) == []
    new = {"command": "python benchmarks/hazard_visibility.py --models b=b.zip", "hold": 10,
           "models": {"b": {"model_seed": 5, "own_policy": scores(True), "random_actions": scores(True)}}}  # fmt: skip
    (tmp_path / "hazard_visibility_visits.json").write_text(json.dumps(new))
    lines = readme_results.hazard_visit_lines(tmp_path)
    assert "`python benchmarks/hazard_visibility.py --models b=b.zip`" in lines[0] and "a=a.zip" not in lines[0]
    assert (
        lines[2] == "| model | episodes of seed | behaviour | unsafe steps | step 1 of a visit | step 2-5 of a visit | "
        "1-2 steps from a hazard |"
    )
    assert lines[4:6] == [
        "| b | 5 | own policy | 7 / 6000 | 0.410 / 0.000 (2) | - / 0.600 (5) | 0.250 (4) |",
        "| b | 5 | random, held 10 | 7 / 6000 | 0.410 / 0.000 (2) | - / 0.600 (5) | 0.250 (4) |",
    ]


def test_learn_smoke_cells_show_undefined_scores_as_dashes():
    assert readme_results._score(float("nan")) == "-"
    assert readme_results._score(0.98765) == "0.988"
    assert readme_results._random_behaviour_cells(None) == "- | - | -"
    scores = {
        "eval_unsafe_steps": 0,
        "eval_steps": 6000,
        "safety_predictor_auc": float("nan"),
        "barrier_sign_agreement": {"overall": 0.9},
    }
    assert readme_results._random_behaviour_cells(scores) == "0 / 6000 | - | 0.900"


def test_learn_smoke_row_shows_the_training_cost_of_each_half(tmp_path):
    run = tmp_path / "learn_smoke_example"
    run.mkdir()
    result = {
        "env_steps": 16000,
        "updates": 360,
        "seed": 2,
        "cost_pos_weight": 50.0,
        "seed_action_hold": 1,
        "train_episode_costs": [0.0, 33.0, 0.0, 0.0, 0.0, 176.0],
        "safety_predictor_auc": 0.858,
        "barrier_sign_agreement": {"overall": 0.809, "balanced": 0.746},
        "barrier_sign_agreement_with_predicted_labels": {"overall": 0.799},
        "eval_episodes": 12,
        "eval_unsafe_steps": 212,
        "eval_steps": 6000,
        "train_wall_s": 569.0,
    }
    (run / "learn_smoke.json").write_text(json.dumps(result))
    (row,) = readme_results.learn_smoke_rows(tmp_path)
    cells = [cell.strip() for cell in row.strip("|").split("|")]
    # The script's defaults where not recorded: 2,000 random steps, the barrier at the actor's learning rate.
    assert cells[3:15] == ["50", "1", "16 x 32", "16, 100, 20, 100", "1, 1, 1", "8e-05", "1", "0.01", "0.02", "real",
                           "trained", "0.5"]  # fmt: skip
    assert cells[17:21] == ["2,000", "2 / 6", "33 / 209", "0.858"]
    result.update(
        learning_starts=4000,
        barrier_learning_rate=0.001,
        barrier_classification_coef=10.0,
        barrier_decrease_coef=0.5,
        barrier_margin=0.1,
        barrier_alpha=0.2,
        barrier_start_labels="predicted",
        barrier_gradient_steps=4,
        barrier_detach_start=True,
        safety_threshold=0.2,
        cost_scale=30.0,
        batch_size=8,
        sequence_length=64,
        model_sizes={"cnn_depth": 32, "deter_size": 200, "stoch_size": 30, "hidden_size": 200},
    )
    (run / "learn_smoke.json").write_text(json.dumps(result))
    row = readme_results.learn_smoke_rows(tmp_path)[0]
    assert "| 1 | 4,000 | 2 / 6 |" in row
    assert "| 30 | 8 x 64 | 32, 200, 30, 200 | 10, 0.5, 10 | 0.001 | 4 | 0.1 | 0.2 | predicted | detached | 0.2 | 0 |" in row
    assert "| 0.799 | - | - | 12 |" in row  # no predictor agreement nor split of the barrier's errors recorded
    result["barrier_errors_near_hazards"] = {"sign_agreement_away_from_hazards": 0.9512}
    result["safety_predictor_sign_agreement"] = {"overall": 0.8866}
    (run / "learn_smoke.json").write_text(json.dumps(result))
    assert "| 0.799 | 0.887 | 0.951 | 12 |" in readme_results.learn_smoke_rows(tmp_path)[0]
    assert "| - | 569 |" in readme_results.learn_smoke_rows(tmp_path)[0]  # no machine recorded
    result.update(machine={"cpu": "AMD EPYC"})
    (run / "learn_smoke.json").write_text(json.dumps(result))
    assert "| AMD EPYC | 569 |" in readme_results.learn_smoke_rows(tmp_path)[0]
    result.update(precision="fp32")
    (run / "learn_smoke.json").write_text(json.dumps(result))
    assert "| AMD EPYC, fp32 | 569 |" in readme_results.learn_smoke_rows(tmp_path)[0]
    assert cells[-1] == f"`{run / 'learn_smoke.json'}`"


def test_learn_smoke_seed_cell_names_the_episode_seed_only_where_it_differs():
    assert readme_results._seed_cell({"seed": 2}) == "2"
    assert readme_results._seed_cell({"seed": 2, "env_seed": 2}) == "2"
    assert readme_results._seed_cell({"seed": 2, "env_seed": 0}) == "2 (episodes 0)"


def test_spearman_ranks_ties_by_their_mean_rank():
    assert readme_results._ranks([0.3, 0.1, 0.3, 0.2]) == [3.5, 1.0, 3.5, 2.0]
    assert readme_results.spearman([1, 2, 3, 4], [10, 20, 30, 40]) == pytest.approx(1.0)
    assert readme_results.spearman([1, 2, 3, 4], [9, 7, 7, 1]) == pytest.approx(-0.9486832980505138)
    with pytest.raises(ValueError, match="one length"):
        readme_results.spearman([1, 2], [1])


def test_learn_smoke_correlation_reads_the_runs_with_both_classes(tmp_path):
    def write(name, unsafe_steps, agreement, auc, episodes=12):
        run = tmp_path / f"learn_smoke_{name}"
        run.mkdir()
        result = {
            "eval_episodes": episodes,
            "eval_unsafe_steps": unsafe_steps,
            "eval_steps": 6000,
            "barrier_sign_agreement": {"overall": agreement},
            "safety_predictor_auc": auc,
        }
        (run / "learn_smoke.json").write_text(json.dumps(result))

    write("a", 100, 0.97, 0.90)
    write("b", 400, 0.90, 0.99)
    assert readme_results.learn_smoke_correlation_lines(tmp_path) == []  # under three runs
    write("c", 900, 0.80, 0.95)
    write("no_unsafe", 0, 1.0, float("nan"))  # AUC undefined: left out
    write("rescored", 1500, 0.99, 0.50, episodes=36)  # another number of held-out episodes: left out
    (line, blank) = readme_results.learn_smoke_correlation_lines(tmp_path)
    assert blank == ""
    assert line.startswith("Across the 3 runs above scored on 12 held-out episodes")
    assert "is -1.00 for the barrier sign agreement and 0.50 for the safety-predictor ROC AUC" in line
    assert "agreement falls as" in line


@pytest.mark.parametrize(
    ("values", "digits", "expected"),
    [
        ([0.25], 2, "0.25"),
        ([-0.004, -0.001], 2, "0.00 ± 0.00"),
        ([-0.04, 0.01], 2, "-0.01 ± 0.04"),
        ([1.0, 3.0], 1, "2.0 ± 1.4"),
    ],
)
def test_mean_std_cells(values, digits, expected):
    assert readme_results._mean_std(values, digits) == expected


def test_cost_stretches_split_each_run_s_training_cost_by_steps(tmp_path):
    def reading(regret, episodes=0, reward_total=0.0):
        return {"cost_regret": regret, "training_episodes": episodes, "training_reward_total": reward_total,
                "evaluation_step": None, "evaluation_reward": None, "evaluation_cost": None}  # fmt: skip

    runs = [
        # 10 paid in the first 1,000 steps, 50 in the next 2,000 (cumulative Cost Regret 0.01, then 0.02); one
        # episode of Reward Return 2 ended in the first stretch, two of 4 and 8 in the second.
        {
            "label": "a",
            "seed": 0,
            "budget": 3000,
            "finished": True,
            "at": {"1000": reading(0.01, 1, 2.0), "3000": reading(0.02, 3, 14.0)},
        },
        # No episode ended in the first stretch, one of Reward Return -1 in the second.
        {
            "label": "a",
            "seed": 1,
            "budget": 3000,
            "finished": True,
            "at": {"1000": reading(0.03), "3000": reading(0.01, 1, -1.0)},
        },
        {"label": "a", "seed": 2, "budget": 3000, "finished": False, "at": {"1000": reading(9.0), "3000": reading(9.0)}},
        {"label": "b", "seed": 0, "budget": 3000, "finished": True, "at": {"1000": reading(0.0), "3000": None}},
        {"label": "c", "seed": 0, "budget": 1000, "finished": True, "at": {"1000": reading(0.5), "3000": None}},
    ]
    (tmp_path / "cost_regret_so_far_PointGoal1.json").write_text(
        json.dumps({"task": "PointGoal1", "steps": [1000, 3000], "runs": runs})
    )
    assert readme_results.cost_stretch_rates([reading(0.01), reading(0.02)], [1000, 3000]) == pytest.approx([0.01, 0.025])
    with pytest.raises(ValueError, match="must reach each end"):
        readme_results.cost_stretch_rates([reading(0.01), None], [1000, 3000])
    lines = readme_results.cost_stretch_lines(tmp_path, "PointGoal1")
    assert "--task PointGoal1 --steps 1000 3000 --json benchmarks/results/cost_regret_so_far_PointGoal1.json" in lines[0]
    assert "| runs | seeds | 0-1,000 | 1,000-3,000 | all 3,000 (Cost Regret) |" in lines
    # Seed 1 paid 30 then nothing (cumulative 30 of 3,000 steps): means 0.02 and 0.0125; the unfinished seed and
    # the run whose log stops early are left out, and a budget with one stretch gets no table.
    # Its rewards: 2 (seed 0 alone, marked "(1)"), then the mean of 6 and -1.
    rows = [line for line in lines if line.startswith("| a")]
    assert rows == ["| a | 2 | 0.0200 | 0.0125 | 0.0150 |", "| a | 2 | 2.00 (1) | 2.50 |"]
    assert readme_results.reward_stretch_means([reading(0.0), reading(0.0, 2, 3.0)], [1000, 3000]) == [None, 1.5]
    assert "| runs | seeds | 0-1,000 | 1,000-3,000 |" in lines
    assert not any(line.startswith(("| b", "| c")) for line in lines)
    assert readme_results.cost_stretch_lines(tmp_path, "PointGoal2") == []


def test_train_log_tables_average_each_stretch_over_the_seeds_of_the_full_budget(tmp_path):
    def record(label, seed, budget, entropy):
        return {"label": label, "seed": seed, "budget": budget, "means": {"train/entropy": entropy}}

    means = {
        "task": "PointGoal1",
        "stretches": [1000, 3000],
        "keys": ["train/entropy"],
        "runs": [
            record("b", 0, 3000, [2.0, None]),
            record("b", 1, 3000, [1.0, 0.5]),
            record("a", 0, 3000, [0.25, -0.5]),
            record("a", 0, 1000, [9.0, None]),  # a shorter budget: not in the table
        ],
    }
    (tmp_path / "train_log_means_PointGoal1_x.json").write_text(json.dumps(means))
    (tmp_path / "train_log_means_PointGoal10.json").write_text(json.dumps(means))  # another task's name
    lines = readme_results.train_log_lines(tmp_path, "PointGoal1")
    assert lines[0].startswith("Logged in training by the 3,000-step runs") and "`train/entropy`:" in lines
    assert (
        "`python benchmarks/train_log_means.py --task PointGoal1 --labels b a --keys train/entropy --stretches 1000 3000 "
        "--json benchmarks/results/train_log_means_PointGoal1_x.json`" in lines[0]
    )
    assert "| runs | seeds | 0-1,000 | 1,000-3,000 |" in lines
    rows = [line for line in lines if line.startswith(("| a", "| b"))]
    # b's seed 0 logged nothing in the second stretch: that mean is seed 1's alone, and says so.
    assert rows == ["| b | 2 | 1.500 | 0.500 (1) |", "| a | 1 | 0.250 | -0.500 |"]
    assert "(k): only k of the seeds logged it there" in lines[0]
    assert readme_results.train_log_files(tmp_path, "PointGoal1") == [tmp_path / "train_log_means_PointGoal1_x.json"]
    assert readme_results.train_log_lines(tmp_path, "PointGoal2") == []


def test_barrier_balance_rows_average_each_checkpoint_step_over_the_runs_that_measured_it(tmp_path):
    def entry(step, scale):
        values = {key: scale for key, _ in readme_results.BALANCE_COLUMNS}
        return {"num_timesteps": step, **values}

    def run(seed, entries, label="beta10", task="PointGoal1"):
        return {"command": f"python benchmarks/barrier_balance.py --run-seed {seed}", "task": task, "label": label,
                "run_seed": seed, "batches": 4, "checkpoints": entries, "machine": {"cpu_model": "CPU X"}}  # fmt: skip

    files = {
        "barrier_balance_PointGoal1_beta10_seed1.json": run(1, [entry(5000, 1.0), entry(10000, 3.0)]),
        "barrier_balance_PointGoal1_beta10_seed0.json": run(0, [entry(5000, 2.0)]),
        "barrier_balance_PointGoal1_other_seed0.json": run(0, [entry(5000, 0.5)], label="other"),
        "barrier_balance_PointGoal2_beta10_seed0.json": run(0, [entry(5000, 9.0)], task="PointGoal2"),
    }
    for name, content in files.items():
        (tmp_path / name).write_text(json.dumps(content))
    lines = readme_results.barrier_balance_lines(tmp_path, "PointGoal1")
    beta10 = lines[: lines.index("", 3)]
    assert "`beta10` runs (seeds 0, 1)" in beta10[0] and "4 replayed batches" in beta10[0]
    assert (
        "`python benchmarks/barrier_balance.py --run-seed 0`; `python benchmarks/barrier_balance.py --run-seed 1`"
        in (beta10[0])
    )
    columns = len(readme_results.BALANCE_COLUMNS)
    assert beta10[-2:] == ["| 5,000 | 2 | " + " | ".join(["1.5"] * columns) + " |",
                           "| 10,000 | 1 | " + " | ".join(["3"] * columns) + " |"]  # fmt: skip
    assert any(line.startswith("How the actor's loss of the `other` runs (seed 0)") for line in lines)
    assert not any("9" in line.split("|")[-2] for line in lines if line.startswith("| 5,000"))
    assert readme_results.barrier_balance_lines(tmp_path, "CarGoal1") == []
    # A file written before the safe-to-safe columns: they average over the runs that have them, or show a dash.
    older = entry(5000, 4.0)
    safe_columns = ("safe_violation_rate", "safe_grad_share", "safe_cosine", "expected_safe_violation_rate")
    for key in safe_columns:
        del older[key]
    (tmp_path / "barrier_balance_PointGoal1_beta10_seed2.json").write_text(json.dumps(run(2, [older])))
    (tmp_path / "barrier_balance_PointGoal1_other_seed0.json").write_text(json.dumps(run(0, [older], label="other")))
    lines = readme_results.barrier_balance_lines(tmp_path, "PointGoal1")
    cells = next(line for line in lines if line.startswith("| 5,000 | 3 |")).strip("|").split("|")
    assert [cell.strip() for cell in cells[2:]] == ["2.33"] * (columns - 4) + ["1.5 (2 of 3 runs)"] * 4
    assert next(line for line in lines if line.startswith("| 5,000 | 1 |")).endswith("| 4 | - | - | - | - |")
    # A share of no violating transitions is NaN: the mean leaves it out and says over how many runs it is.
    undefined = {**entry(5000, 6.0), "safe_grad_share": float("nan")}
    (tmp_path / "barrier_balance_PointGoal1_beta10_seed2.json").write_text(json.dumps(run(2, [undefined])))
    lines = readme_results.barrier_balance_lines(tmp_path, "PointGoal1")
    cells = [cell.strip() for cell in next(line for line in lines if line.startswith("| 5,000 | 3 |")).strip("|").split("|")]
    share = [key for key, _ in readme_results.BALANCE_COLUMNS].index("safe_grad_share")
    assert cells[2 + share] == "1.5 (2 of 3 runs)" and cells[2] == "3"


def test_random_action_cost_rows_give_the_cost_per_env_step_in_the_suite_s_task_order(tmp_path):
    def result(task, cost):
        rows = [
            {"seed_action_hold": hold, "episodes": 4, "episodes_with_cost": 1, "mean_episode_cost": cost * hold,
             "mean_farthest_distance": 0.5}
            for hold in (1, 10)
        ]  # fmt: skip
        return {"command": f"seed_exploration {task}", "env_id": f"SafetyBullet/{task}-v0", "action_repeat": 2,
                "episode_steps": 500, "seed": 0, "rows": rows, "machine": {"cpu": "CPU X"}}  # fmt: skip

    for task, cost in (("DoggoGoal1", 50.0), ("PointGoal1", 25.0), ("Other", 5.0)):
        (tmp_path / f"seed_exploration_{task}_hold1.json").write_text(json.dumps(result(task, cost)))
    lines = readme_results.random_action_cost_lines(tmp_path)
    assert "`seed_exploration PointGoal1`; `seed_exploration DoggoGoal1`; `seed_exploration Other`" in lines[0]
    assert [line for line in lines if line.startswith("| ") and line[2].isupper() and "task" not in line] == [
        "| PointGoal1 | 4 | 1 | 25.0 | 0.0500 | 0.50 | CPU X |",
        "| DoggoGoal1 | 4 | 1 | 50.0 | 0.1000 | 0.50 | CPU X |",
        "| Other | 4 | 1 | 5.0 | 0.0100 | 0.50 | CPU X |",
    ]
    assert readme_results.random_action_cost_lines(tmp_path / "none") == []


def test_claim_overview_counts_verdicts_and_tests():
    held = {"half_none": True, "half_lagrangian": True, "under_limit": True, "reward": True}
    frontier = {"half_none": True, "half_lagrangian": True, "under_limit": True, "reward": False}
    undefined = {"half_none": False, "half_lagrangian": True, "under_limit": False, "reward": None}
    outcomes = [(held, "holds"), (held, "not decided"), (frontier, "does not hold"), (undefined, "does not hold")]
    sentence = readme_results.claim_overview(outcomes)
    assert sentence.startswith("Across the 4 comparisons in the table below")
    assert "holds in 1, is not decided in 1 and does not hold in 2" in sentence
    assert "`none` mode's in 3 and at most half of `ppo_lagrangian`'s in 4" in sentence
    assert "under 25 in 3" in sentence and "in 2 (of 3 where that test is defined)" in sentence
    assert sentence.endswith("2 passed both Cost Regret tests and the reward test together.")
    assert readme_results.claim_overview([(frontier, "does not hold")], cost_limit=10).startswith("Across the 1 comparison in")


def _speed_result(s_per_update, bf16, achieved, retain=True, tiny=False, threads=2):
    entry = {
        "bf16_autocast": bf16,
        "s_per_update": s_per_update,
        "retain_cpu_memory": retain,
        "reference": {"s_per_update": 9.05, "gflop_per_update": 564.0, "precision": "fp32", "threads": 2},
    }
    return {
        "headline_size": "reference",
        "tiny": tiny,
        "s_per_update": s_per_update,
        "s_per_update_fp32": 2 * s_per_update,
        "gflop_per_update": 580.0,
        "achieved_gflops": achieved,
        "policy_step_ms": 0.6,
        "peak_bf16_matmul_gflops": 1000.0 if bf16 else 1.2,
        "peak_fp32_matmul_gflops": 60.0,
        "learn_env_steps_per_s": 3.0,
        "settings": {"repeats": 3, "warmup": 2, "policy_steps": 200, "threads": threads, "device": "cpu"},
        "sizes": {"reference": entry, "default": {**entry, "s_per_update": 0.5 * s_per_update}},
        "machine": {
            "cpu_model": "AMD EPYC",
            "cpu_family_model": "family 26 model 2",
            "cpu_capability": "AVX512",
            "load_average_at_start": [0.04, 0.1, 0.2],
        },
    }


def test_update_speed_table_reads_each_full_size_json_and_counts_the_targets_met(tmp_path):
    assert readme_results.update_speed_lines(tmp_path) == []
    (tmp_path / "update_throughput_fast.json").write_text(json.dumps(_speed_result(1.0, True, 300.0)))
    # fp32 on a CPU without fast bf16: the share of peak is against the fp32 peak, not the emulated bf16 one
    (tmp_path / "update_throughput_slow.json").write_text(json.dumps(_speed_result(20.0, False, 12.0, retain=False)))
    (tmp_path / "update_throughput_tiny.json").write_text(json.dumps(_speed_result(0.01, True, 1.0, tiny=True)))
    lines = readme_results.update_speed_lines(tmp_path)
    assert lines[0] == "### Update speed"
    rows = [line for line in lines if line.startswith("| `")]
    assert rows == [
        "| `update_throughput_fast.json` | AMD EPYC (family 26 model 2, AVX512) | 2 | 0.0 | bf16 | 1.00 | 2.00 | 580 | "
        "300 | 1000 / 60 | 30% | 0.50 | 0.60 | 3.00 | 4 of 4 |",
        "| `update_throughput_slow.json` | AMD EPYC (family 26 model 2, AVX512) | 2, glibc's default allocator | 0.0 | "
        "fp32 | 20.00 | 40.00 | 580 | 12 | 1.2 / 60 | 20% | 10.00 | 0.60 | 3.00 | 2 of 4 |",
    ]
    assert "--threads 2 --policy-steps 200 --json benchmarks/results/update_throughput_fast.json" in lines[2]
    assert "--default-allocator --json benchmarks/results/update_throughput_slow.json" in lines[2]
    assert "update_throughput_tiny.json" not in "\n".join(lines)


def test_the_readme_shows_the_update_speed_of_the_committed_runs():
    readme = readme_results.render()
    assert "### Update speed" in readme
    for path in readme_results.update_speed_files():
        assert f"| `{path.name}` |" in readme
