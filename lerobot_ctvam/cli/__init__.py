"""Command lines: ``ctvam-eval-async`` and ``ctvam-params`` (``ctvam-record`` lives with the sims, ``ctvam-bench`` with the benchmarks)."""
