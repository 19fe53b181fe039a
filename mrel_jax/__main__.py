"""``python -m mrel_jax``: the same command line as ``mrel-jax`` (`mrel_jax.app.cli.main`)."""

from .app.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
