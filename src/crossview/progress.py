"""One progress helper so every long loop looks the same.

On a terminal: a tqdm bar on stderr. Elsewhere (CI, a log file, a pipe): a plain
log line at most every 15 s, so long work is never silent. CROSSVIEW_PROGRESS=0
turns both off, =1 forces the bar.
"""
from __future__ import annotations

import logging
import os
import sys
from typing import Iterable, TypeVar

from tqdm.auto import tqdm

T = TypeVar("T")
log = logging.getLogger("crossview.progress")


class _ToLog:
    """A file-like sink turning tqdm's carriage-return updates into log lines."""

    def write(self, s: str) -> None:
        s = s.strip("\r\n ")
        if s:
            log.info(s)

    def flush(self) -> None:
        pass


def progress(iterable: Iterable[T] | None = None, *, total: int | None = None, desc: str = "", unit: str = "it"):
    flag = os.environ.get("CROSSVIEW_PROGRESS")
    if flag is not None and flag.lower() in ("0", "", "false", "no"):
        return tqdm(iterable, total=total, disable=True)
    if flag is not None or sys.stderr.isatty():
        return tqdm(iterable, total=total, desc=desc, unit=unit, dynamic_ncols=True, leave=False, file=sys.stderr)
    # delay: a short loop says nothing (and a one-line error stays one line)
    return tqdm(iterable, total=total, desc=desc, unit=unit, file=_ToLog(), mininterval=15.0, delay=15.0,
                ncols=80, ascii=True)
