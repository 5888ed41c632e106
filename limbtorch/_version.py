"""The package version (one place: the package, model files and benchmarks read it)."""

__version__ = "0.1.0"
