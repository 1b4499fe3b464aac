"""When progress bars are drawn: the one rule every bar of labelkit follows.

A bar is drawn only when its caller wants one (``progress``), ``TQDM_DISABLE`` is unset
(or ``0`` / ``false``), and stderr is a terminal: a log file or a pipe gets no cursor
codes and no bar printed twice. ``labelkit ... --quiet`` sets ``TQDM_DISABLE=1`` for the
process and the processes it starts (pool workers, torchrun's). It lives here, beside
``schemas.errors``, because every package of the toolkit draws bars and this one
imports nothing but the standard library.
"""

from __future__ import annotations

import os
import sys

QUIET_ENV = "TQDM_DISABLE"
"""The environment variable tqdm itself reads; set (not 0/false), no bar is drawn."""


def bars_enabled(progress: bool = True, stream=None) -> bool:
    """Whether to draw a progress bar on ``stream`` (default stderr); see the module."""
    if not progress:
        return False
    if os.environ.get(QUIET_ENV, "").strip().lower() not in ("", "0", "false", "no"):
        return False
    stream = sys.stderr if stream is None else stream
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # closed, or not a file
        return False
