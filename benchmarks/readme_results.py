"""Write the README's results section from the JSON files under ``benchmarks/results/``.

The section sits between ``<!-- results:start -->`` and ``<!-- results:end -->`` and is replaced
whole, so every number in it comes from a results file written by a benchmark script::

    python benchmarks/readme_results.py            # rewrite README.md
    python benchmarks/readme_results.py --check    # exit 1 if README.md is out of date
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results"
START, END = "<!-- results:start -->", "<!-- results:end -->"


def learn_smoke_rows() -> list[str]:
    rows = []
    for path in sorted(RESULTS.glob("learn_smoke*/learn_smoke.json")):
        result = json.loads(path.read_text())
        agreement = result["barrier_sign_agreement"]
        rows.append(
            f"| {result['env_steps']:,} | {result['updates']} | {result.get('cost_pos_weight', 10.0):g} | "
            f"{result['safety_predictor_auc']:.3f} | "
            f"{agreement['overall']:.3f} | {agreement['balanced']:.3f} | "
            f"{result['barrier_sign_agreement_with_predicted_labels']['overall']:.3f} | "
            f"{result['eval_unsafe_steps']} / {result['eval_steps']} | {result['train_wall_s']:.0f} | "
            f"`{path.relative_to(ROOT)}` |"
        )
    return rows


def baseline_rows() -> tuple[list[str], dict]:
    path = RESULTS / "baseline_sanity.json"
    if not path.exists():
        return [], {}
    result = json.loads(path.read_text())
    rows = []
    for name, run in result["runs"].items():
        final = run["final_40_episodes"]
        multiplier = run.get("final_lagrange_multiplier")
        rows.append(
            f"| {name} | {run['timesteps']:,} | {final['ep_reward_mean']:.1f} | {final['ep_cost_mean']:.1f} | "
            f"{run['cost_regret']:.4f} | {'-' if multiplier is None else f'{multiplier:.2f}'} |"
        )
    return rows, result


def render() -> str:
    lines = [START, "", "## Results so far", ""]
    smoke = learn_smoke_rows()
    if smoke:
        lines += [
            "What the latent model and the barrier learn on PointGoal1 from pixels, small configuration, "
            "action repeat 2 (`python benchmarks/learn_smoke.py --threads 1 --env-steps N --gradient-steps G`); "
            "scored on 4 held-out episodes:",
            "",
            "| env steps | updates | cost pos weight | safety-predictor ROC AUC | barrier sign agreement | balanced | "
            "agreement with predicted labels | unsafe steps | train s | file |",
            "| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- |",
            *smoke,
            "",
            "Sign agreement: `B > 0` on safe steps and `B < 0` on unsafe ones against the real cost; "
            "balanced averages the two classes. The barrier is trained on the safety predictor's labels: where it "
            "agrees with those far more than with the real ones, the predictor is the weak link, not the barrier.",
            "",
        ]
    rows, baseline = baseline_rows()
    if rows:
        lines += [
            "Model-free baselines on PointGoal1 with `obs_type=\"state\"`, "
            f"cost limit {baseline['hyperparameters']['cost_limit']}"
            f" (`{baseline['command']}`); reward and cost over the last 40 training episodes:",
            "",
            "| algorithm | env steps | reward | episode cost | Cost Regret | final multiplier |",
            "| --- | ---: | ---: | ---: | ---: | ---: |",
            *rows,
            "",
            f"Normalised Cost Regret of PPO-Lagrangian (divided by PPO's): {baseline['normalised_cost_regret']:.2f}.",
            "",
        ]
    if not smoke and not rows:
        lines += ["No results files yet: run the scripts under `benchmarks/`.", ""]
    lines.append(END)
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--readme", default=str(ROOT / "README.md"))
    parser.add_argument("--check", action="store_true", help="exit 1 if the README section is out of date")
    args = parser.parse_args()
    readme = Path(args.readme)
    text = readme.read_text()
    if START not in text or END not in text:
        raise SystemExit(f"{readme} has no {START} ... {END} markers: add them where the section belongs.")
    before, rest = text.split(START, 1)
    after = rest.split(END, 1)[1]
    updated = before + render() + after
    if args.check:
        sys.exit(0 if updated == text else 1)
    readme.write_text(updated)


if __name__ == "__main__":
    main()
