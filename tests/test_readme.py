"""The README's numbers and configuration reference agree with the code and the reference run.

The results table is regenerated from ``docs/results/summary.json`` (a full ``mrel-jax
reproduce`` of the current code, kept in the repository and regenerated when results change on
purpose) and must stand in the README verbatim; so must the configuration reference generated
from the settings. The reference summary must also come from the current code's structure: its
keys are the ones a fresh run writes.
"""

import json
from pathlib import Path

from mrel_jax import experiment
from mrel_jax.app import config, readme, report

ROOT = Path(__file__).resolve().parents[1]
SUMMARY = json.loads((ROOT / "docs" / "results" / "summary.json").read_text())
README = (ROOT / "README.md").read_text()


def test_readme_results_table_is_the_reference_runs():
    assert readme.between(README, "results") == report.results_table(SUMMARY)


def test_readme_configuration_reference_is_generated_from_the_settings():
    assert readme.between(README, "config-reference") == config.reference_markdown()


def test_reference_summary_is_a_full_default_run_of_the_current_structure():
    inp = SUMMARY["inputs"]
    default = experiment.paper_config()
    assert inp["task"]["cycles"] == default.task.cycles
    assert inp["runs"] == default.reliability.runs and inp["seed"] == default.reliability.seed
    assert inp["fresh_runs"] == default.reliability.fresh_runs
    assert inp["paper_variant"] == default.optimizer.paper_variant
    for key in ("feasible_interval", "feasible_interval_tracking_only", "paper_readings",
                "confirmations", "readings", "reliability_at_matched"):
        assert key in SUMMARY, key
    assert set(SUMMARY["confirmations"]) >= set(experiment.CANDIDATES)
