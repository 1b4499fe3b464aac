"""Exit codes and the user-error family of every ``labelkit`` command.

Exit codes: 0 success; 1 a stage ran but some shards failed; 2 bad input (config,
paths, arguments, data) with nothing written; 130 interrupted.

``UsageError`` is bad command-line or data input: its message is one line that names
the file, field or argument and what was expected. The CLI prints it as
``labelkit COMMAND: error: MESSAGE`` and exits 2.
"""

from __future__ import annotations

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT, EXIT_INTERRUPTED = 0, 1, 2, 130


class UsageError(ValueError):
    """Bad command-line or data input; the message says what to give instead."""
