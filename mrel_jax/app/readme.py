"""The documentation's generated blocks: the README's results table (from the reference summary
kept in ``docs/results/summary.json``), docs/configuration.md's reference (from the settings) and
docs/usage.md's study example (the file ``docs/results/study_example.toml`` itself).

``python -m mrel_jax.app.readme [REPO] [SUMMARY.json]`` rewrites the blocks in place;
``tests/test_readme.py`` checks that they agree with what these functions generate, so the
documentation cannot drift from the code or from the reference run.
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

from . import config, report

# Each generated block and the file (relative to the repository) that holds it.
BLOCKS = {"results": "README.md", "config-reference": "docs/configuration.md",
          "study-example": "docs/usage.md"}
# The study spec the usage guide shows, verbatim (relative to the repository).
STUDY_EXAMPLE = "docs/results/study_example.toml"


def block(name: str, summary: dict, repo: Path = Path(".")) -> str:
    if name == "results":
        return report.results_table(summary)
    if name == "study-example":
        return "```toml\n" + (Path(repo) / STUDY_EXAMPLE).read_text("utf-8") + "```\n"
    return config.reference_markdown()


def between(text: str, name: str) -> str:
    """The text between ``<!-- name:begin -->`` and ``<!-- name:end -->``."""
    m = re.search(rf"<!-- {name}:begin -->\n(.*?)<!-- {name}:end -->", text, re.S)
    if m is None:
        raise ValueError(f"{name}: no <!-- {name}:begin/end --> markers in the README")
    return m.group(1)


def update(text: str, summary: dict, names=tuple(BLOCKS), repo: Path = Path(".")) -> str:
    for name in names:
        body = block(name, summary, repo)
        text = re.sub(rf"(<!-- {name}:begin -->\n).*?(<!-- {name}:end -->)",
                      lambda m: m.group(1) + body + m.group(2), text, flags=re.S)
    return text


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    repo = Path(argv[0] if argv else ".")
    summary = json.loads(Path(argv[1] if len(argv) > 1 else repo / "docs/results/summary.json")
                         .read_text())
    for name, rel in BLOCKS.items():
        path = repo / rel
        path.write_text(update(path.read_text(), summary, (name,), repo))
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
