"""``ctvam-bench``: latency, FLOPs, training throughput, success at an equal budget, rollouts, and their plots (the ``[bench]`` extra)."""
