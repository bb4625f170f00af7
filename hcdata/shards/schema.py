"""The shards schema in code: names, versions and the error type shared by the writer
(pack), the reader and verify. docs/format.md "Shards" is the same contract in prose."""
from __future__ import annotations

from pathlib import Path

from hcdata import format as fmt

try:  # optional codecs; a shard written with them needs the plugin to be read
    import hdf5plugin  # noqa: F401
except ImportError:  # pragma: no cover - depends on the environment
    hdf5plugin = None

SHARD_FORMAT = "humancrafter-shards"
SHARD_VERSION = 1
INDEX_FORMAT = "humancrafter-shards-index"
INDEX_FILE = "index.json"
SCANS_GROUP = "scans"
LABELS = "labels"
LABEL_VIEWS = "label_views"  # int32 [L]: view index of each label map
META_JSON = "meta_json"  # uint8 bytes of the source meta.json, verbatim
BODY_GROUP = "body"


class ShardError(RuntimeError):
    """A shards folder that is missing, inconsistent or fails validation."""


def needs_plugin(compression: str) -> bool:
    """Whether shards written with this codec need the hdf5plugin package to be read."""
    return compression.removesuffix("+shuffle").startswith(("blosc", "zstd"))


def read_index(shards_dir: str | Path) -> dict:
    return fmt.read_checked_json(Path(shards_dir) / INDEX_FILE, INDEX_FORMAT, SHARD_VERSION, ShardError,
                                 missing="missing (run hcdata pack first)")


def decode_strs(values) -> list[str]:
    """h5py string datasets/attributes (bytes or str) as a list of str."""
    return [v.decode() if isinstance(v, bytes) else str(v) for v in values]
