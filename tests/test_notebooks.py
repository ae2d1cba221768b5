"""The tutorial notebooks: stored clean, and each runs top to bottom in fast mode and draws a plot."""

import json
import sys
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOK_FOLDER = Path(__file__).resolve().parents[1] / "notebooks"
NOTEBOOKS = sorted(NOTEBOOK_FOLDER.glob("*.ipynb"))
EXPECTED = ["01_quickstart", "02_inside_the_latent_model", "03_your_own_env", "04_compare_methods"]
KERNEL_NAME = "sb3-latent-barrier-tests"
#: Seconds one cell may take in fast mode (the whole of a notebook takes well under a minute here).
CELL_TIMEOUT = 300


def test_the_four_tutorials_are_there() -> None:
    assert [path.stem for path in NOTEBOOKS] == EXPECTED


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda path: path.stem)
def test_notebook_is_stored_clean_and_valid(path: Path) -> None:
    notebook = nbformat.read(path, as_version=4)
    nbformat.validate(notebook)
    code_cells = [cell for cell in notebook.cells if cell.cell_type == "code"]
    assert code_cells, f"{path.name} has no code"
    assert all(cell.outputs == [] and cell.execution_count is None for cell in code_cells), f"{path.name} holds outputs"
    first = notebook.cells[0]
    assert first.cell_type == "markdown" and "SB3LB_FAST" in first.source, "the first cell must explain fast mode"


@pytest.fixture
def kernel_name(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> str:
    """A kernel spec running this interpreter, in fast mode, found before any user-wide ``python3`` spec."""
    spec_folder = tmp_path / "jupyter" / "kernels" / KERNEL_NAME
    spec_folder.mkdir(parents=True)
    spec = {
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": "sb3-latent-barrier tests",
        "language": "python",
    }
    (spec_folder / "kernel.json").write_text(json.dumps(spec))
    monkeypatch.setenv("JUPYTER_PATH", str(tmp_path / "jupyter"))
    monkeypatch.setenv("SB3LB_FAST", "1")  # the kernel inherits this environment
    monkeypatch.setenv("MPLBACKEND", "module://matplotlib_inline.backend_inline")
    return KERNEL_NAME


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda path: path.stem)
def test_notebook_runs_in_fast_mode_and_plots(path: Path, kernel_name: str) -> None:
    notebook = nbformat.read(path, as_version=4)
    client = NotebookClient(
        notebook,
        timeout=CELL_TIMEOUT,
        kernel_name=kernel_name,
        allow_errors=False,
        resources={"metadata": {"path": str(NOTEBOOK_FOLDER)}},
    )
    client.execute()  # raises CellExecutionError, naming the cell, on any error
    outputs = [output for cell in notebook.cells if cell.cell_type == "code" for output in cell.outputs]
    assert not [output for output in outputs if output.output_type == "error"]
    images = [output for output in outputs if "image/png" in output.get("data", {})]
    assert images, f"{path.name} drew no plot"
    printed = "".join(output.get("text", "") for output in outputs if output.output_type == "stream")
    assert "Fast mode" in printed, f"{path.name} did not run in fast mode"


def test_compare_notebook_draws_the_results_files_it_finds(tmp_path: Path, kernel_name: str) -> None:
    results = tmp_path / "benchmarks" / "results"
    results.mkdir(parents=True)
    runs = [
        {
            "algorithm": algorithm,
            "safety_mode": mode,
            "seed": seed,
            "env_steps": 100_000,
            "reward_return": reward + seed,
            "cost_return": cost,
            "cost_regret": regret,
            "wall_s": 10.0,
            "machine": "hand-made",
        }
        for algorithm, mode, reward, cost, regret in [
            ("latent_barrier", "barrier", 15.0, 10.0, 0.01),
            ("latent_barrier", "none", 18.0, 40.0, 0.04),
            ("ppo", None, 12.0, 50.0, 0.05),
        ]
        for seed in (0, 1)
    ]
    # Two runs as the suite writes them: another configuration of the barrier mode (its label names the tag), an
    # on-policy-like env_steps past the budget, and the suite's own normalisation.
    runs += [
        {
            **runs[0],
            "seed": seed,
            "env_steps": 100_000 + 48 * seed,
            "budget": 100_000,
            "cost_regret": 0.02,
            "label": "latent_barrier-barrier@pixels-small-beta10",
            "normalised_cost_regret": 0.3 + 0.1 * seed,
            "normalised_by": {"label": "ppo@state", "budget": 100_000, "cost_regret": 0.06},
        }
        for seed in (0, 1)
    ]
    (results / "PointGoal1.json").write_text(json.dumps({"task": "PointGoal1", "runs": runs}))
    (results / "PointGoal2.json").write_text(json.dumps({"task": "PointGoal2", "runs": [{"algorithm": "ppo"}]}))
    (results / "env_table.json").write_text(json.dumps({"rows": []}))
    notebook = nbformat.read(NOTEBOOK_FOLDER / "04_compare_methods.ipynb", as_version=4)
    client = NotebookClient(
        notebook, timeout=CELL_TIMEOUT, kernel_name=kernel_name, resources={"metadata": {"path": str(tmp_path)}}
    )
    client.execute()  # in tmp_path, so the notebook finds the hand-made results folder
    outputs = [output for cell in notebook.cells if cell.cell_type == "code" for output in cell.outputs]
    printed = "".join(output.get("text", "") for output in outputs if output.output_type == "stream")
    assert "loaded 8 runs on ['PointGoal1']" in printed
    assert "skipped PointGoal2.json" in printed and "skipped env_table.json" in printed
    assert "NO BENCHMARK RESULTS" not in printed and "ppo_lagrangian" not in printed  # nothing was trained
    # Normalised by PPO's Cost Regret of 0.05: the barrier mode's 0.01 gives 0.20.
    assert "latent_barrier (barrier)" in printed and "normalised 0.20 (by ppo)" in printed
    # The tagged configuration is its own group, of both seeds (one budget), with the file's normalised values.
    tagged = [line for line in printed.splitlines() if "@pixels-small-beta10" in line]
    assert len(tagged) == 1 and "Cost Regret 0.0200" in tagged[0] and "normalised 0.35 (by ppo@state)" in tagged[0]
    assert any("image/png" in output.get("data", {}) for output in outputs)
