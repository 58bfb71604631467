"""Where :func:`jaxilc.sweep` runs its chunks: in this process, or on a Dask cluster."""

from jaxilc._sweep import DaskExecutor, InProcess

__all__ = ["DaskExecutor", "InProcess"]
