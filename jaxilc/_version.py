"""The installed package's version, read from its metadata (the one in pyproject.toml)."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("jaxilc")
except PackageNotFoundError:  # imported from a source tree that pip has not installed
    __version__ = "0+unknown"
