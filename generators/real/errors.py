"""The one exception of the real-data path.

``RealDataError`` is raised when a frame (or the whole input folder) cannot be used:
a missing or corrupt file, missing intrinsics, sizes that do not match, impossible
depth values. Its message always names the frame and the problem. Problems that
concern a single object (an empty mask, a mask without depth, too few points) are
not errors: the object is kept and its ``fit_quality.reason`` says what went wrong.
"""

from __future__ import annotations

from schemas.errors import InputError


class RealDataError(InputError):
    """A real RGB-D frame or its side files cannot be used; the message says which and why."""

    def __init__(self, frame: str, problem: str) -> None:
        self.frame = frame
        self.problem = problem
        super().__init__(f"frame {frame!r}: {problem}")
