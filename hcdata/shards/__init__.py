"""Shards stage: pack renders into HDF5 shards (source: read a scan folder; writer: one shard
file; manifest: index.json, split, lock; merge: job-array parts; pack: the run), the reader the
trainer uses (reader: ``open_shards``), and the checker (verify). The schema names live in
schema; docs/format.md "Shards" is the same contract in prose. Imports the contracts only."""
from .reader import ShardSet, open_shards
from .schema import (BODY_GROUP, INDEX_FILE, INDEX_FORMAT, LABEL_VIEWS, LABELS, META_JSON, SCANS_GROUP,
                     SHARD_FORMAT, SHARD_VERSION, ShardError, needs_plugin, read_index)

__all__ = ["BODY_GROUP", "INDEX_FILE", "INDEX_FORMAT", "LABEL_VIEWS", "LABELS", "META_JSON", "SCANS_GROUP",
           "SHARD_FORMAT", "SHARD_VERSION", "ShardError", "ShardSet", "needs_plugin", "open_shards",
           "read_index"]
