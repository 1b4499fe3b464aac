"""Errors of stored data that ``schemas`` finds when it reads a file.

    DataError(ValueError)        a file or a stored value is damaged or not what its
     |                           schema says; the message names the file or the sample
     +-- DamagedFile             a shard's bytes fail their manifest's size or sha256,
     |                           a Parquet page checksum, or cannot be decoded at all
     +-- InvalidOrder            a decoded ``order`` is not a permutation of the
                                 sample's object ids
     +-- codec.DecodeError       a stored image cannot be decoded

The ``labelkit`` CLI reports every ``DataError`` as bad input: one line, exit 2.
"""

from __future__ import annotations


class DataError(ValueError):
    """A file or stored value is damaged or invalid; the message names the file or sample."""


class DamagedFile(DataError):
    """A shard file does not match its manifest or its own checksums, or is unreadable."""


class InvalidOrder(DataError):
    """A stored pick order is not a permutation of the sample's object ids."""
