"""A faster LeRobotDataset reader for numeric windows such as point clouds, installed on import.

LeRobot 0.6.1 reads each training window (2 observation steps, 16 actions) through Hugging Face
`datasets`' python formatter: every (512, 3) point cloud becomes nested python lists and then a tensor,
about 47 ms per sample here, so a batch of 128 costs about 6 s against a 0.5 s PocketDP3 step.

This module replaces `DatasetReader._query_hf_dataset` with a version that serves fixed-shape numeric
columns (float / int, any shape) from numpy arrays extracted once per process from the memory-mapped
Arrow table, and hands every other column (images, strings) to LeRobot's own code. The values and dtypes
are the same as LeRobot's (tests/test_fast_loading.py checks it on a real dataset). It speeds up any
policy trained in a process that imported this package, LeRobot's diffusion policy included.
Set POCKETDP3_FAST_LOADER=0 to keep LeRobot's reader.
"""

from __future__ import annotations

import logging
import os

import numpy as np
import torch

logger = logging.getLogger(__name__)

_CACHE_ATTR = "_pocketdp3_array_cache"
_NUMERIC_KINDS = "fiub"  # float, int, uint, bool


def _column_array(hf_dataset, key: str) -> np.ndarray | None:
    """The whole column as one numpy array (num_rows, *shape), or None for non-numeric columns."""
    feature = hf_dataset.features.get(key)
    if feature is None or type(feature).__name__ in ("Image", "Video", "Audio"):
        return None
    column = hf_dataset.data.column(key).combine_chunks()
    try:
        array = column.to_numpy(zero_copy_only=False)
    except (NotImplementedError, ValueError, TypeError):
        return None
    if array.dtype == object:  # lists of equal length: stack them (e.g. state vectors stored as sequences)
        try:
            array = np.stack([np.asarray(x) for x in array])
        except ValueError:
            return None
    if array.dtype.kind not in _NUMERIC_KINDS:
        return None
    return array


def _cache_for(reader, keys) -> dict[str, np.ndarray]:
    cache = reader.__dict__.get(_CACHE_ATTR)
    if cache is None or cache["dataset_id"] != id(reader.hf_dataset):
        cache = {"dataset_id": id(reader.hf_dataset), "arrays": {}, "skip": set()}
        reader.__dict__[_CACHE_ATTR] = cache
    arrays, skip = cache["arrays"], cache["skip"]
    for key in keys:
        if key not in arrays and key not in skip:
            array = _column_array(reader.hf_dataset, key)
            if array is None:
                skip.add(key)
            else:
                arrays[key] = array
    return arrays


class _FastReaderMarker:
    """Set on every DatasetReader. LeRobot's DataLoader workers are spawned (not forked) and unpickle the
    dataset; unpickling this marker imports this module and installs the fast reader there too."""

    def __reduce__(self):
        return (_marker_after_install, ())


def _marker_after_install() -> _FastReaderMarker:
    install()
    return _FastReaderMarker()


def install() -> bool:
    """Patches LeRobot's DatasetReader; returns False (and changes nothing) where that is not possible."""
    if os.environ.get("POCKETDP3_FAST_LOADER", "1") == "0":
        return False
    try:
        from lerobot.datasets.dataset_reader import DatasetReader
    except ImportError:
        return False
    original = getattr(DatasetReader, "_query_hf_dataset", None)
    if original is None or getattr(original, "_pocketdp3_fast", False):
        return original is not None

    def _query_hf_dataset(self, query_indices: dict[str, list[int]]) -> dict:
        video_keys = set(self._meta.video_keys)
        keys = [k for k in query_indices if k not in video_keys]
        arrays = _cache_for(self, keys)
        result = {}
        rest = {k: v for k, v in query_indices.items() if k not in arrays}
        if rest:
            result.update(original(self, rest))
        mapping = self._absolute_to_relative_idx
        for key in keys:
            if key in arrays:
                idx = query_indices[key] if mapping is None else [mapping[i] for i in query_indices[key]]
                result[key] = torch.from_numpy(arrays[key][idx])
        return result

    original_init = DatasetReader.__init__

    def __init__(self, *args, **kwargs):
        original_init(self, *args, **kwargs)
        self._pocketdp3_marker = _FastReaderMarker()

    _query_hf_dataset._pocketdp3_fast = True
    _query_hf_dataset.__wrapped__ = original
    __init__.__wrapped__ = original_init
    DatasetReader._query_hf_dataset = _query_hf_dataset
    DatasetReader.__init__ = __init__
    logger.debug("PocketDP3 fast numeric reader installed on LeRobot's DatasetReader")
    return True


def uninstall() -> None:
    from lerobot.datasets.dataset_reader import DatasetReader

    current = DatasetReader._query_hf_dataset
    if getattr(current, "_pocketdp3_fast", False):
        DatasetReader._query_hf_dataset = current.__wrapped__
        DatasetReader.__init__ = DatasetReader.__init__.__wrapped__
