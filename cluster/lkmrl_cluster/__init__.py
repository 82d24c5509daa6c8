"""lkmrl on Ray: training sweeps (`sweep`) and fleet-scale bag evaluation
(`fleet-eval`) as Ray Core tasks, each of which runs one of the release
binaries (`lkmrl-train`, `lkmrl-bag`) as a subprocess. See docs/cluster.md.
"""

__version__ = "0.1.0"
