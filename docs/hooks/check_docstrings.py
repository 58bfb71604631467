"""mkdocs hook: every function and class that ``jaxilc``, ``jaxilc.models``, ``jaxilc.plots``
or ``jaxilc.stage`` exports needs a docstring, or the strict build fails (a warning from a
hook is an error under ``strict: true``)."""

import inspect
import logging

log = logging.getLogger("mkdocs.hooks.check_docstrings")


def on_config(config):
    import importlib

    for module in ("jaxilc", "jaxilc.models", "jaxilc.plots", "jaxilc.stage"):
        mod = importlib.import_module(module)
        for name in sorted(n for n in vars(mod) if not n.startswith("_")):
            obj = getattr(mod, name)
            if inspect.ismodule(obj) or not (inspect.isclass(obj) or inspect.isfunction(obj)):
                continue
            if getattr(obj, "__module__", "").split(".")[0] != "jaxilc":
                continue  # imported from elsewhere (numpy, pathlib, ...), not exported
            if not (inspect.getdoc(obj) or "").strip():
                log.warning(f"{module}.{name} is exported but has no docstring")
    return config
