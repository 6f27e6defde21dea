"""The ``fusion`` service of the distributed runtime (see docs/runtime.md)."""
