"""The ground floor of the error family, and the errors of stored data that ``schemas``
finds when it reads a file.

``InputError`` is the one base of every bad-input error in the project (command line,
config, stored data, real frames, credentials): the ``labelkit`` CLI catches it and
exits 2 with one line. It lives here, on the lowest floor, so that every package can
derive from it without importing upward::

    InputError(ValueError)
     +-- labelkit.errors.UsageError (ConfigError, ManifestMismatch, DamagedShard)
     +-- generators.real.errors.RealDataError
     +-- vlm_clients.calls.MissingCredentials
     +-- schemas.io.SchemaVersionError, schemas.cache.CacheError,
     |   schemas.upgrade.UpgradeError
     +-- DataError (below)

    DataError(InputError)        a file or a stored value is damaged or not what its
     |                           schema says; the message names the file or the sample
     +-- DamagedFile             a shard's bytes fail their manifest's size or sha256,
     |                           a Parquet page checksum, or cannot be decoded at all
     +-- InvalidOrder            a decoded ``order`` is not a permutation of the
                                 sample's object ids
     +-- codec.DecodeError       a stored image cannot be decoded

The ``labelkit`` CLI reports every ``InputError`` as bad input: one line, exit 2.
"""

from __future__ import annotations


class InputError(ValueError):
    """Bad input (arguments, config, stored data, real frames, credentials); the message
    names the file, field or flag and what was expected. Exit 2, never a bug."""


class DataError(InputError):
    """A file or stored value is damaged or invalid; the message names the file or sample."""


class DamagedFile(DataError):
    """A shard file does not match its manifest or its own checksums, or is unreadable."""


class InvalidOrder(DataError):
    """A stored pick order is not a permutation of the sample's object ids."""
