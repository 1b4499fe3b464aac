"""labelkit: build, label and consume the Manipulation Ordering Benchmark."""

__version__ = "0.1.0"
