"""The README's generated blocks: the results table (from the reference summary kept in
``docs/results/summary.json``) and the configuration reference (from the settings).

``python -m mrel_jax.app.readme [README.md] [SUMMARY.json]`` rewrites the blocks in place;
``tests/test_readme.py`` checks that they agree with what these functions generate, so the
README cannot drift from the code or from the reference run.
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

from . import config, report

BLOCKS = ("results", "config-reference")


def block(name: str, summary: dict) -> str:
    if name == "results":
        return report.results_table(summary)
    return config.reference_markdown()


def between(text: str, name: str) -> str:
    """The text between ``<!-- name:begin -->`` and ``<!-- name:end -->``."""
    m = re.search(rf"<!-- {name}:begin -->\n(.*?)<!-- {name}:end -->", text, re.S)
    if m is None:
        raise ValueError(f"{name}: no <!-- {name}:begin/end --> markers in the README")
    return m.group(1)


def update(text: str, summary: dict) -> str:
    for name in BLOCKS:
        body = block(name, summary)
        text = re.sub(rf"(<!-- {name}:begin -->\n).*?(<!-- {name}:end -->)",
                      lambda m: m.group(1) + body + m.group(2), text, flags=re.S)
    return text


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    readme = Path(argv[0] if argv else "README.md")
    summary = json.loads(Path(argv[1] if len(argv) > 1 else "docs/results/summary.json")
                         .read_text())
    readme.write_text(update(readme.read_text(), summary))
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
