"""Logging to the terminal (stderr) and to `WS/log.txt`."""
from __future__ import annotations

import logging
import sys
from pathlib import Path

LOGGER_NAME = "crossview"
_FMT = "%(asctime)s %(levelname)-7s %(name)s: %(message)s"


def get_logger(name: str | None = None) -> logging.Logger:
    return logging.getLogger(LOGGER_NAME if not name else f"{LOGGER_NAME}.{name}")


def setup_logging(verbose: bool = False, quiet: bool = False) -> None:
    root = logging.getLogger(LOGGER_NAME)
    root.setLevel(logging.DEBUG)
    for h in list(root.handlers):
        if getattr(h, "_crossview_console", False):
            root.removeHandler(h)
    console = logging.StreamHandler(sys.stderr)
    console._crossview_console = True  # type: ignore[attr-defined]
    console.setLevel(logging.DEBUG if verbose else logging.WARNING if quiet else logging.INFO)
    console.setFormatter(logging.Formatter("%(levelname)s %(message)s" if not verbose else _FMT))
    root.addHandler(console)
    root.propagate = False


def attach_workspace_log(log_path: Path) -> logging.Handler:
    """Add a file handler for one workspace; returns it so the caller can detach it."""
    log_path.parent.mkdir(parents=True, exist_ok=True)
    handler = logging.FileHandler(log_path, encoding="utf-8")
    handler.setLevel(logging.DEBUG)
    handler.setFormatter(logging.Formatter(_FMT))
    logging.getLogger(LOGGER_NAME).addHandler(handler)
    return handler


def detach(handler: logging.Handler) -> None:
    logging.getLogger(LOGGER_NAME).removeHandler(handler)
    handler.close()
