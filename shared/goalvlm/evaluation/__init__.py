"""Evaluation at scale: episodes in parallel worker processes on the in-process fast path, resumable
per-episode results, and the paper's tables and figures."""
