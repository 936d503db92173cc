"""contactjax.data: training windows from rendered trajectories, on device or on disk.

On device: `make_pool` / `make_pools` (sim + render into a compact `Pool`), `sample_batch`
(pure, jit-able) -> `Batch`. On disk: `generate_dataset` (resumable shards + manifest) and
`open_dataset(...).batches()` -> `Batch` (numpy, shuffled, checksums verified).
"""

from contactjax.data.device import check_pool, make_pool, make_pools, split_keys
from contactjax.data.generate import generate_dataset
from contactjax.data.shards import (
    CorruptShardError,
    DiskDataset,
    ManifestMismatchError,
    open_dataset,
    pool_from_record,
)
from contactjax.data.windows import (
    Batch,
    Pool,
    all_windows,
    frame_stacks,
    gather_windows,
    pool_counts,
    sample_batch,
    sample_indices,
    start_range,
)

__all__ = ["Batch", "CorruptShardError", "DiskDataset", "ManifestMismatchError", "Pool",
           "all_windows", "check_pool", "frame_stacks", "gather_windows", "generate_dataset",
           "make_pool", "make_pools", "open_dataset", "pool_counts", "pool_from_record",
           "sample_batch", "sample_indices", "split_keys", "start_range"]
