"""Typed values that cross module boundaries: scans, pairs, configs and (later) the label-store schema.

Nothing here imports torch, open3d, Ray or HTTP code: every layer may depend on schemas/.
"""

SCHEMA_VERSION = 1
