"""Progress bars for the long commands (reproduce, study): tqdm on stderr, a terminal only.

stdout stays the command's result (a table, JSON) whatever happens here: bars are written to
stderr, and only when stderr is a terminal (tqdm's ``disable=None``), never under ``--quiet``.
Library code wraps its long loops in ``bar``; the command line's ``--quiet`` calls ``set_quiet``.
"""

from __future__ import annotations

import sys
from typing import Iterable, Iterator, Optional

_quiet = False


def set_quiet(quiet: bool) -> None:
    """``--quiet``: no bar at all, even on a terminal."""
    global _quiet
    _quiet = bool(quiet)


def bar(iterable: Iterable, total: Optional[int] = None, desc: str = "", unit: str = "it") -> Iterator:
    """``iterable``, with a tqdm bar on stderr when that is a terminal and not ``--quiet``."""
    if _quiet:
        return iter(iterable)
    from tqdm import tqdm

    return iter(tqdm(iterable, total=total, desc=desc, unit=unit, file=sys.stderr, disable=None, leave=False,
                     dynamic_ncols=True))
