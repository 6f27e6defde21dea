"""The ``sim`` service of the distributed runtime (see docs/runtime.md)."""
