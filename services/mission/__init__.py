"""The ``mission`` service of the distributed runtime (see docs/runtime.md)."""
