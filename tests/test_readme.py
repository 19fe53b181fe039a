"""The README's numbers and docs/configuration.md's reference agree with the code and the reference run.

The results table is regenerated from ``docs/results/summary.json`` (a full ``mrel-jax
reproduce`` of the current code, kept in the repository and regenerated when results change on
purpose) and must stand in the README verbatim; so must the configuration reference generated
from the settings, in docs/configuration.md. The reference summary must also come from the current code's structure: its
keys are the ones a fresh run writes.
"""

import json
from pathlib import Path

from mrel_jax import experiment
from mrel_jax.app import config, readme, report

ROOT = Path(__file__).resolve().parents[1]
SUMMARY = json.loads((ROOT / "docs" / "results" / "summary.json").read_text())
README = (ROOT / "README.md").read_text()
CONFIGURATION = (ROOT / "docs" / "configuration.md").read_text()


def test_readme_results_table_is_the_reference_runs():
    assert readme.between(README, "results") == report.results_table(SUMMARY)


def test_configuration_reference_is_generated_from_the_settings():
    assert CONFIGURATION.count("<!-- config-reference:begin -->") == 1
    assert readme.between(CONFIGURATION, "config-reference") == config.reference_markdown()


def test_usage_guide_study_block_is_the_example_file():
    usage = (ROOT / "docs" / "usage.md").read_text()
    example = (ROOT / readme.STUDY_EXAMPLE).read_text()
    assert usage.count("<!-- study-example:begin -->") == 1
    assert readme.between(usage, "study-example") == "```toml\n" + example + "```\n"


def test_regenerating_the_blocks_changes_nothing(tmp_path):
    # The command that refreshes the blocks, run on a copy, must leave the files as they are:
    # otherwise the stored documents and the generator disagree about where a block lives.
    (tmp_path / "docs" / "results").mkdir(parents=True)
    for rel in (*readme.BLOCKS.values(), "docs/results/summary.json", readme.STUDY_EXAMPLE):
        (tmp_path / rel).write_text((ROOT / rel).read_text())
    assert readme.main([str(tmp_path)]) == 0
    for rel in readme.BLOCKS.values():
        assert (tmp_path / rel).read_text() == (ROOT / rel).read_text(), rel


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
