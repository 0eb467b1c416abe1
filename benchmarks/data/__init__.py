"""Demonstrations on disk and in memory: the scripted collector (`python -m benchmarks.data.collect`), the
shard format (shards), the LeRobot v2.1 and v3.0 export/import (lerobot, lerobot_format), the training reader
(loader: frames, batches, prefetch) and atomic file writes (fileio). Imports no training or evaluation.
"""
