"""Stage reports (`WS/<stage>/report.json`): what a stage did, with what, how fast.

A report is written last, after every output of the stage is in place, so its
presence marks a completed stage for resumption.
"""
from __future__ import annotations

import platform
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import psutil

from crossview import __version__
from crossview.io.atomic import write_json


def _tree_rss(proc: psutil.Process) -> int:
    total = 0
    try:
        total = proc.memory_info().rss
        for child in proc.children(recursive=True):
            try:
                total += child.memory_info().rss
            except psutil.Error:
                pass
    except psutil.Error:
        pass
    return total


class PeakMemory:
    """Samples the RSS of this process and its children (local Dask workers included)."""

    def __init__(self, interval_s: float = 0.2):
        self.interval_s = interval_s
        self.peak_bytes = 0
        self._stop = threading.Event()
        self._proc = psutil.Process()
        self._thread = threading.Thread(target=self._run, daemon=True, name="peak-rss")

    def _run(self):
        while not self._stop.is_set():
            self.peak_bytes = max(self.peak_bytes, _tree_rss(self._proc))
            self._stop.wait(self.interval_s)

    def __enter__(self) -> "PeakMemory":
        self.peak_bytes = _tree_rss(self._proc)
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()
        self.peak_bytes = max(self.peak_bytes, _tree_rss(self._proc))

    @property
    def peak_mb(self) -> float:
        return self.peak_bytes / 2**20


@dataclass
class StageReport:
    stage: str
    config_hash: str = ""
    parameters: dict[str, Any] = field(default_factory=dict)
    inputs: list[str] = field(default_factory=list)
    outputs: list[str] = field(default_factory=list)
    counts: dict[str, Any] = field(default_factory=dict)
    timings_s: dict[str, float] = field(default_factory=dict)
    wall_time_s: float = 0.0
    peak_rss_mb: float = 0.0
    extra: dict[str, Any] = field(default_factory=dict)

    def phase(self, name: str) -> "_Phase":
        """`with report.phase("matching"): ...` adds the phase's wall time."""
        return _Phase(self, name)

    def to_dict(self) -> dict[str, Any]:
        return {
            "stage": self.stage,
            "crossview_version": __version__,
            "python": platform.python_version(),
            "host": platform.node(),
            "finished_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "config_hash": self.config_hash,
            "parameters": self.parameters,
            "inputs": self.inputs,
            "outputs": self.outputs,
            "counts": self.counts,
            "timings_s": self.timings_s,
            "wall_time_s": round(self.wall_time_s, 3),
            "peak_rss_mb": round(self.peak_rss_mb, 1),
            **({"extra": self.extra} if self.extra else {}),
        }

    def write(self, path: str | Path) -> Path:
        return write_json(path, self.to_dict())


class _Phase:
    def __init__(self, report: StageReport, name: str):
        self.report, self.name = report, name

    def __enter__(self):
        self.t0 = time.perf_counter()
        return self

    def __exit__(self, *exc):
        dt = time.perf_counter() - self.t0
        self.report.timings_s[self.name] = round(self.report.timings_s.get(self.name, 0.0) + dt, 4)
