"""``python -m mrel_jax``: the same command line as ``mrel-jax`` (`mrel_jax.cli.main`)."""

from .cli import main

if __name__ == "__main__":
    raise SystemExit(main())
