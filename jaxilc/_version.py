"""The installed package's version, read from its metadata (the one in pyproject.toml)."""

from importlib.metadata import version

__version__ = version("jaxilc")
