"""Arrow schemas, record dataclasses, shard naming and readers (numpy, pyarrow and cv2 only)."""

from schemas.arrow import SCHEMA_VERSION

__all__ = ["SCHEMA_VERSION"]
