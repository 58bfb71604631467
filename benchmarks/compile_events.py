"""JAX's compile events summed in a process: the trace, lowering and XLA compile time of
every program, and the longest compiles by name. Used by ``compile_time.py`` for a command,
and as a pytest plugin for the test suite:

``python -m pytest -p benchmarks.compile_events`` (from the repository root) prints, after
the run, each process's wall time and compile totals (with pytest-xdist: every worker's,
written to a temporary folder and read back by the controller).
"""

from __future__ import annotations

import collections
import json
import logging
import os
import re
import tempfile
import time
from pathlib import Path

import jax

_FINISHED = re.compile(r"Finished XLA compilation of (.+) in ([0-9.eE+-]+) sec")
PHASES = ("jaxpr_trace", "jaxpr_to_mlir_module", "backend_compile")


class CompileEvents(logging.Handler):
    """Listens from :meth:`start` on: ``totals``/``counts`` per phase, ``programs`` as
    ``(seconds, name)`` of each XLA compile."""

    def __init__(self):
        super().__init__()
        self.totals, self.counts, self.programs = collections.Counter(), collections.Counter(), []
        self.started = time.perf_counter()

    def start(self) -> CompileEvents:
        jax.monitoring.register_event_duration_secs_listener(self._event)
        logger = logging.getLogger("jax")
        logger.addHandler(self)
        logger.propagate = False  # the compile log comes here, not to the terminal
        jax.config.update("jax_log_compiles", True)
        self.started = time.perf_counter()
        return self

    def _event(self, event, seconds, **_):
        if event.startswith("/jax/core/compile/"):
            phase = event.rsplit("/", 1)[1].removesuffix("_duration")
            self.totals[phase] += seconds
            self.counts[phase] += 1

    def emit(self, record):
        match = _FINISHED.search(record.getMessage())
        if match:
            self.programs.append((float(match.group(2)), match.group(1)))

    def summary(self, top: int = 5) -> dict:
        return {"wall_s": time.perf_counter() - self.started,
                "phases": {p: [round(self.totals[p], 2), self.counts[p]] for p in PHASES},
                "longest": sorted(self.programs, reverse=True)[:top]}


def describe(summary: dict, label: str) -> str:
    lines = [f"{label}: {summary['wall_s']:.1f} s"]
    lines += [f"  {phase}: {seconds:.1f} s over {count} programs" for phase, (seconds, count) in
              summary["phases"].items()]
    lines += [f"    {seconds:6.1f} s  {name}" for seconds, name in summary["longest"]]
    return "\n".join(lines)


# -- pytest plugin ---------------------------------------------------------------------------
_EVENTS: CompileEvents | None = None
_FOLDER = "COMPILE_EVENTS_FOLDER"


def pytest_configure(config):
    global _EVENTS
    if not hasattr(config, "workerinput"):  # the controller (or a run without xdist)
        os.environ.setdefault(_FOLDER, tempfile.mkdtemp(prefix="compile_events_"))
    _EVENTS = CompileEvents().start()


def pytest_sessionfinish(session):
    folder = Path(os.environ[_FOLDER])
    (folder / f"{os.getpid()}.json").write_text(json.dumps(_EVENTS.summary()))


def pytest_terminal_summary(terminalreporter):
    folder = Path(os.environ[_FOLDER])
    for path in sorted(folder.glob("*.json")):
        summary = json.loads(path.read_text())
        if summary["phases"]["backend_compile"][1]:
            terminalreporter.write_line(describe(summary, f"process {path.stem}"))
