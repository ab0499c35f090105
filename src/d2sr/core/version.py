"""d2sr's version, the one place it is written: pyproject.toml reads it, `d2sr.__version__` and
each run's provenance give it. Here in the core, so that code below the package's facade can
name it without importing that facade."""

__version__ = "0.1.0"
