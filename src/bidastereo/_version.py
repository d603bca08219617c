"""The version of the package (one place: ``bidastereo.__version__`` and ``predict.json`` read it)."""

__version__ = "0.2.0"
