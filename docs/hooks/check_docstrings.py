"""mkdocs hook: every name ``jaxilc`` exports needs a docstring, or the strict build fails
(a warning from a hook is an error under ``strict: true``)."""

import inspect
import logging

log = logging.getLogger("mkdocs.hooks.check_docstrings")


def on_config(config):
    import jaxilc

    for name in sorted(n for n in dir(jaxilc) if not n.startswith("_")):
        obj = getattr(jaxilc, name)
        if inspect.ismodule(obj) or not (inspect.isclass(obj) or callable(obj)):
            continue
        if not (inspect.getdoc(obj) or "").strip():
            log.warning(f"jaxilc.{name} is exported but has no docstring")
    return config
