"""Child process of tests/test_workflows.py: runs ``mrel-jax reproduce`` (the command line's
``cli.main``, every default stage) on each configuration given, one after another in this
process (so that cells of one arm share traced programs), and then the Python API's
``report.render`` on the record the command rendered.

    python tests/_workflow_driver.py RESULTS.json CONFIG OUT [CONFIG OUT ...]

A CONFIG may carry extra flags after ``::``, comma-separated (``c.toml::--allow-infeasible``).

Writes one entry per configuration into RESULTS.json: the exit status, the last lines of stderr,
the files the run directory holds, and the names ``report.render(record)`` returns (None when
the command failed before a record existed).
"""

from __future__ import annotations

import contextlib
import io
import json
import sys
from pathlib import Path


def main(argv):
    import mrel_jax.experiment
    from mrel_jax.app import cli, report

    results_path, pairs = Path(argv[0]), list(zip(argv[1::2], argv[2::2]))
    results = []
    real_run = mrel_jax.experiment.run
    for config, out in pairs:
        config, _, flags = config.partition("::")
        flags = [f for f in flags.split(",") if f]
        captured = {}

        def capture(*args, **kwargs):
            captured["record"] = real_run(*args, **kwargs)
            return captured["record"]

        mrel_jax.experiment.run = capture
        err = io.StringIO()
        try:
            with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
                rc = cli.main(["reproduce", "--config", config, "--out", out, "-q", *flags])
        except Exception as exc:  # a bug: reported by the test with its message
            rc, err = -1, io.StringIO(err.getvalue() + f"\n{type(exc).__name__}: {exc}")
        finally:
            mrel_jax.experiment.run = real_run
        rendered = None
        if "record" in captured:
            rendered = sorted(report.render(captured["record"]))
        files = sorted(p.name for p in Path(out).iterdir()) if Path(out).is_dir() else []
        results.append({"config": config, "out": out, "rc": rc,
                        "stderr": err.getvalue()[-3000:], "files": files,
                        "rendered": rendered})
        results_path.write_text(json.dumps(results, indent=1))  # what finished, if cut short


if __name__ == "__main__":
    main(sys.argv[1:])
