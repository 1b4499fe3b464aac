"""Exit codes and the error family of every ``labelkit`` command.

Exit codes: 0 success; 1 a stage ran but some shards failed (or ``info --verify``
found damage); 2 bad input (config, paths, arguments, data) with nothing written;
3 an unexpected internal error (a bug: the traceback is in the log named on screen);
130 interrupted.

The family (all print as one line ``labelkit COMMAND: error: MESSAGE`` and exit 2) has
one base, ``schemas.errors.InputError``, on the lowest floor; the errors of stored data
(``DataError``, ``DecodeError``, ``SchemaVersionError``, ``CacheError``), of real frames
(``RealDataError``) and of credentials (``MissingCredentials``) derive from it too::

    InputError(ValueError)
     +-- UsageError                 bad command-line or data input
     +-- ConfigError                a config file or override (names file and key)
     +-- ManifestMismatch           a folder holds another stage's or config's output
     +-- DamagedShard               a shard's bytes do not match its manifest
     +-- EmptyOutput                rows in, nothing usable out (the message says why)

Any other exception is unexpected: the CLI prints one short line and the path of a
log holding the traceback (``--debug`` prints the traceback instead).
"""

from __future__ import annotations

from schemas.errors import InputError

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT, EXIT_INTERNAL, EXIT_INTERRUPTED = 0, 1, 2, 3, 130


class UsageError(InputError):
    """Bad command-line or data input; the message says what to give instead."""


class ConfigError(UsageError):
    """A config file or override is wrong; the message names the file and the key."""


class ManifestMismatch(UsageError):
    """The output folder holds a manifest of another config or stage."""


class DamagedShard(UsageError):
    """A shard file is missing or its bytes no longer match its manifest entry."""


class EmptyOutput(UsageError):
    """A stage read rows but has nothing to give the next one (no valid label, no sample
    exported, an empty benchmark shown); the message says why."""


class StepFailed(RuntimeError):
    """A step ran but some of its shards failed (their summary was printed above); the
    CLI prints the one-line message and exits 1, and a rerun resumes the step."""
