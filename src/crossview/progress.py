"""One progress-bar helper so every long loop looks the same (tqdm on stderr).

Bars hide themselves when stderr is not a terminal unless CROSSVIEW_PROGRESS=1.
"""
from __future__ import annotations

import os
import sys
from typing import Iterable, TypeVar

from tqdm.auto import tqdm

T = TypeVar("T")


def _enabled() -> bool:
    flag = os.environ.get("CROSSVIEW_PROGRESS")
    if flag is not None:
        return flag not in ("0", "", "false", "no")
    return sys.stderr.isatty()


def progress(iterable: Iterable[T] | None = None, *, total: int | None = None, desc: str = "", unit: str = "it"):
    return tqdm(iterable, total=total, desc=desc, unit=unit, disable=not _enabled(),
                dynamic_ncols=True, leave=False, file=sys.stderr)
