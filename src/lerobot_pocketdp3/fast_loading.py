"""A faster reader of numeric dataset windows (point clouds, states, actions) for PocketDP3's training runs.

LeRobot reads each training window through Hugging Face `datasets`' python formatter: every point cloud becomes
nested python lists and then a tensor, which costs more per sample than a PocketDP3 training step. The reader here
serves the fixed-shape numeric columns (float / int / bool, any shape, no nulls) from numpy arrays extracted once
per process from the Arrow table, and leaves every other column (images, strings, language) and every video to
LeRobot's own code. What it returns is what LeRobot's reader returns for the same indices: the same keys in the same
order, the same tensors with LeRobot's dtypes (``torch.tensor`` of the python values: floats in torch's default
dtype, integers int64), the same ``*_is_pad`` masks and the same clamping of windows at episode boundaries.

The reader follows the installed LeRobot's API, detected from its ``DatasetReader`` (never from a version string):

* a batched reader (``get_items``, LeRobot 0.7): the fast ``get_items`` reads the current rows, the windows and their
  padding of a whole batch with numpy and finishes every item with LeRobot's own helpers (image transforms, depth
  units, task name). Datasets with videos keep LeRobot's ``get_items``. The first batch each reader serves in a
  process is also read by LeRobot's ``get_items`` and compared key by key; if anything differs (a LeRobot release
  that assembles items differently), that reader logs a warning and keeps LeRobot's reader;
* a per-item reader (``_query_hf_dataset`` of one item's windows, LeRobot 0.6): the fast ``_query_hf_dataset``
  serves the numeric windows and hands the other keys to LeRobot's.

Importing this module changes nothing. :func:`enable` switches the reader on for the process, and PocketDP3's
config calls it when LeRobot asks it for its training windows (``lerobot-train``'s dataset factory does, right
before it builds the dataset), so only a PocketDP3 training run gets it; ``POCKETDP3_FAST_LOADER=0`` keeps LeRobot's
reader there too. Readers built while it is on carry a small marker whose unpickling switches it on in spawned
DataLoader workers; the extracted arrays stay out of the pickle (each process extracts its own).
"""

from __future__ import annotations

import logging
import os

import numpy as np
import torch

logger = logging.getLogger(__name__)

__all__ = ["disable", "enable", "is_enabled", "patched_method"]

_NUMERIC_KINDS = "fiub"  # float, int, uint, bool
_FAST_FLAG = "_pocketdp3_fast"
_STATE_ATTR = "_pocketdp3_marker"
_FLOAT_DTYPES = {torch.float32: np.float32, torch.float64: np.float64}
# What LeRobot 0.7's get_items finishes every item with, from the namespace of its reader module.
_ITEM_HELPERS = ("apply_rgb_transforms", "convert_image_depth_units", "task_name")


def _reader_module():
    import lerobot.datasets.dataset_reader as module

    return module


def patched_method() -> str:
    """The ``DatasetReader`` method the fast reader replaces in the installed LeRobot: ``"get_items"`` where the
    reader assembles a batch of items at once (LeRobot 0.7), ``"_query_hf_dataset"`` where it reads one item's
    windows (LeRobot 0.6)."""
    return "get_items" if hasattr(_reader_module().DatasetReader, "get_items") else "_query_hf_dataset"


def _lerobot_dtype(dtype: np.dtype) -> np.dtype | None:
    """The numpy dtype of the tensor LeRobot makes from a column of `dtype` (``torch.tensor`` of python values), or
    None where the fast reader leaves the column to LeRobot."""
    if dtype.kind == "b":
        return np.dtype(np.bool_)
    if dtype.kind == "i" or (dtype.kind == "u" and dtype.itemsize < 8):
        return np.dtype(np.int64)
    if dtype.kind == "f" and torch.get_default_dtype() in _FLOAT_DTYPES:
        return np.dtype(_FLOAT_DTYPES[torch.get_default_dtype()])
    return None


def _has_nulls(array) -> bool:
    import pyarrow as pa

    if array.null_count:
        return True
    if isinstance(array, pa.ExtensionArray):
        return _has_nulls(array.storage)
    if pa.types.is_list(array.type) or pa.types.is_large_list(array.type) or pa.types.is_fixed_size_list(array.type):
        return _has_nulls(array.flatten())
    return False


def _column_array(hf_dataset, key: str) -> np.ndarray | None:
    """The whole column as one numpy array (num_rows, *shape) in LeRobot's dtype, or None where the column is not
    fixed-shape numeric without nulls (LeRobot's code reads it then)."""
    feature = hf_dataset.features.get(key)
    if feature is None or type(feature).__name__ in ("Image", "Video", "Audio"):
        return None
    # The rows as the dataset presents them (through its indices mapping, if it has one), as Arrow.
    column = hf_dataset.select_columns([key]).with_format("arrow")[:].column(key).combine_chunks()
    if _has_nulls(column):
        return None
    try:
        array = column.to_numpy(zero_copy_only=False)
    except (NotImplementedError, ValueError, TypeError):
        return None
    if array.dtype == object:  # lists of equal length: stack them (e.g. state vectors stored as sequences)
        try:
            array = np.stack([np.asarray(x) for x in array]) if len(array) else None
        except ValueError:
            return None
        if array is None or array.dtype == object:
            return None
    dtype = _lerobot_dtype(array.dtype)
    return None if dtype is None else np.ascontiguousarray(array, dtype=dtype)


class _FastReaderState:
    """What the fast reader keeps for one ``DatasetReader``: the numeric columns of its ``hf_dataset`` as arrays,
    the episode bounds, the absolute -> relative row lookup, and whether its first batch agreed with LeRobot's.

    It is set on every reader built while the fast reader is on. LeRobot's DataLoader workers are spawned (not
    forked) and unpickle the dataset; this object pickles as an empty one whose unpickling switches the fast
    reader on in the worker, so no array travels with the dataset."""

    def __init__(self) -> None:
        self.source = None
        self.arrays: dict[str, np.ndarray] = {}
        self.skip: set[str] = set()
        self.rest_view = None
        self.episodes_source = None
        self.episode_bounds: tuple[np.ndarray, np.ndarray] | None = None
        self.mapping_source = None
        self.lookup: np.ndarray | None = None
        self.checked = False
        self.use_lerobots = False

    def __reduce__(self):
        return (_state_after_enable, ())

    def numeric(self, hf_dataset, keys) -> dict[str, np.ndarray]:
        """The arrays of those of `keys` that are numeric columns of `hf_dataset` (extracted on first use; a new
        dataset or a new transform on it starts afresh, first-batch check included)."""
        source = (hf_dataset, hf_dataset.format["format_kwargs"].get("transform"))
        if self.source is None or any(a is not b for a, b in zip(self.source, source, strict=True)):
            self.__init__()
            self.source = source
        for key in keys:
            if key not in self.arrays and key not in self.skip:
                array = _column_array(hf_dataset, key)
                if array is None:
                    self.skip.add(key)
                else:
                    self.arrays[key] = array
        return self.arrays

    def bounds(self, episodes) -> tuple[np.ndarray, np.ndarray]:
        """Each episode's ``[dataset_from_index, dataset_to_index)``, by row of the metadata's episodes table."""
        if self.episodes_source is not episodes:
            self.episode_bounds = tuple(
                np.asarray(list(episodes[name]), dtype=np.int64) for name in ("dataset_from_index", "dataset_to_index")
            )
            self.episodes_source = episodes
        return self.episode_bounds

    def relative(self, mapping: dict[int, int] | None, absolute: np.ndarray) -> np.ndarray:
        """Absolute frame indices as rows of the (possibly episode-filtered) ``hf_dataset``; KeyError, as LeRobot's
        lookup gives, for an index outside the selected episodes."""
        if mapping is None:
            return absolute
        if self.mapping_source is not mapping:
            keys = np.fromiter(mapping.keys(), dtype=np.int64, count=len(mapping))
            self.lookup = np.full(int(keys.max()) + 2 if len(keys) else 1, -1, dtype=np.int64)
            self.lookup[keys] = np.fromiter(mapping.values(), dtype=np.int64, count=len(mapping))
            self.mapping_source = mapping
        rows = self.lookup[np.clip(absolute, -1, len(self.lookup) - 1)]
        if (rows < 0).any() or (absolute < 0).any():
            raise KeyError(int(absolute[(rows < 0) | (absolute < 0)][0]))
        return rows


def _state_after_enable() -> _FastReaderState:
    enable()
    return _FastReaderState()


def _state(reader) -> _FastReaderState:
    state = reader.__dict__.get(_STATE_ATTR)
    if not isinstance(state, _FastReaderState):
        state = reader.__dict__[_STATE_ATTR] = _FastReaderState()
    return state


def _fast_query_hf_dataset(original):
    """LeRobot 0.6's ``_query_hf_dataset(query_indices)`` (one item's windows) with numeric keys from the arrays."""

    def _query_hf_dataset(self, query_indices: dict[str, list[int]]) -> dict:
        video_keys = set(self._meta.video_keys)
        keys = [k for k in query_indices if k not in video_keys]
        state = _state(self)
        arrays = state.numeric(self.hf_dataset, keys)
        rest = {k: v for k, v in query_indices.items() if k not in arrays}
        result = original(self, rest) if rest else {}
        mapping = self._absolute_to_relative_idx
        for key in keys:
            if key in arrays:
                rows = state.relative(mapping, np.asarray(query_indices[key], dtype=np.int64))
                result[key] = torch.from_numpy(arrays[key][rows])
        return result

    return _query_hf_dataset


def _fast_items(reader, state: _FastReaderState, indices: list[int], query_hf_dataset) -> list[dict] | None:
    """LeRobot 0.7's ``get_items`` for a dataset without videos, numeric columns from the arrays; None where the
    dataset lacks what it needs (its ``index`` / ``episode_index`` columns)."""
    helpers = _reader_module()
    hf_dataset = reader.hf_dataset
    columns = list(hf_dataset.column_names)
    arrays = state.numeric(hf_dataset, columns)
    if "index" not in arrays or "episode_index" not in arrays:
        return None
    rows = np.asarray(indices, dtype=np.int64)
    n = len(rows)
    current = {key: torch.from_numpy(arrays[key][rows]) for key in columns if key in arrays}
    rest = [key for key in columns if key not in arrays]
    if rest:
        if state.rest_view is None:
            state.rest_view = hf_dataset.select_columns(rest)
        current.update(state.rest_view[list(indices)])
    items = [{key: current[key][i] for key in columns} for i in range(n)]

    if reader.delta_indices is not None:
        absolute = arrays["index"][rows]
        starts, ends = state.bounds(reader._meta.episodes)
        episodes = arrays["episode_index"][rows]
        start, end = starts[episodes][:, None], ends[episodes][:, None]
        windows: dict[str, np.ndarray] = {}
        for key, deltas in reader.delta_indices.items():
            positions = absolute[:, None] + np.asarray(deltas, dtype=np.int64)[None, :]
            padding = torch.from_numpy((positions < start) | (positions >= end))
            windows[key] = np.clip(positions, start, end - 1)
            for i in range(n):
                items[i][f"{key}_is_pad"] = padding[i]
        mapping = reader._absolute_to_relative_idx
        by_lerobot = {}
        for key, window in windows.items():
            if key in arrays:
                values = torch.from_numpy(arrays[key][state.relative(mapping, window)])
                for i in range(n):
                    items[i][key] = values[i]
            else:
                by_lerobot[key] = window
        if by_lerobot:
            queries = [{key: window[i].tolist() for key, window in by_lerobot.items()} for i in range(n)]
            for item, values in zip(items, query_hf_dataset(reader, queries), strict=True):
                item.update(values)

    meta = reader._meta
    for item in items:
        helpers.apply_rgb_transforms(item, reader._image_transforms, meta.camera_keys, meta.depth_keys)
        helpers.convert_image_depth_units(item, reader._image_depth_units, reader._depth_output_unit)
        item["task"] = helpers.task_name(meta.tasks, item["task_index"])
    return items


def _first_difference(reference: list[dict], items: list[dict]) -> str | None:
    """Where `items` differ from LeRobot's `reference` (keys, their order, dtypes, shapes, values), or None."""
    if len(reference) != len(items):
        return f"{len(items)} items, LeRobot's reader gave {len(reference)}"
    for ref, item in zip(reference, items, strict=True):
        if list(ref) != list(item):
            return f"keys {list(item)}, LeRobot's reader gave {list(ref)}"
        for key, value in ref.items():
            other = item[key]
            if isinstance(value, torch.Tensor):
                same = (
                    isinstance(other, torch.Tensor)
                    and value.dtype == other.dtype
                    and value.shape == other.shape
                    and bool(((value == other) | ((value != value) & (other != other))).all())
                )
            else:
                same = type(value) is type(other) and value == other
            if not same:
                return f"{key!r}"
    return None


def _rng_states() -> tuple:
    import random

    return torch.random.get_rng_state(), np.random.get_state(), random.getstate()


def _set_rng_states(states: tuple) -> None:
    import random

    torch.random.set_rng_state(states[0])
    np.random.set_state(states[1])
    random.setstate(states[2])


def _fast_get_items(original, query_hf_dataset):
    """LeRobot 0.7's ``get_items(indices)`` with the numeric columns, windows and padding read with numpy."""

    def get_items(self, indices: list[int]) -> list[dict]:
        state = _state(self)
        if state.use_lerobots or self._meta.video_keys:
            return original(self, indices)
        if self.hf_dataset is None:
            self.load_and_activate()
        indices = list(indices)
        if not indices:
            return original(self, indices)
        first = not state.checked
        rng = _rng_states() if first else None  # the first batch is read twice, with the same random draws
        items = _fast_items(self, state, indices, query_hf_dataset)
        if items is None:
            state.use_lerobots = True
            return original(self, indices)
        if first:
            state.checked = True
            _set_rng_states(rng)
            reference = original(self, indices)
            difference = _first_difference(reference, items)
            if difference is not None:
                state.use_lerobots = True
                logger.warning(
                    "PocketDP3's numeric dataset reader differs from LeRobot's on this dataset (%s); this reader "
                    "uses LeRobot's",
                    difference,
                )
                return reference
        return items

    return get_items


def is_enabled() -> bool:
    """Whether this process reads dataset windows through the fast reader."""
    try:
        return getattr(getattr(_reader_module().DatasetReader, patched_method()), _FAST_FLAG, False)
    except ImportError:
        return False


def enable() -> bool:
    """Switches the fast reader on for this process (idempotent); True if it is on afterwards.

    Does nothing and returns False with ``POCKETDP3_FAST_LOADER=0``, or where the installed LeRobot has no
    ``DatasetReader`` of either API (or a batched one without the helpers its items are finished with).
    """
    if os.environ.get("POCKETDP3_FAST_LOADER", "1") == "0":
        return False
    try:
        module = _reader_module()
    except ImportError:
        return False
    reader_class = module.DatasetReader
    name = patched_method()
    original = getattr(reader_class, name, None)
    query = getattr(reader_class, "_query_hf_dataset", None)
    if original is None or query is None:
        return False
    if getattr(original, _FAST_FLAG, False):
        return True
    if name == "get_items":
        if not all(hasattr(module, helper) for helper in _ITEM_HELPERS):
            logger.info("LeRobot's batched DatasetReader lacks %s: PocketDP3 keeps LeRobot's reader", _ITEM_HELPERS)
            return False
        replacement = _fast_get_items(original, query)
    else:
        replacement = _fast_query_hf_dataset(original)

    original_init = reader_class.__init__

    def __init__(self, *args, **kwargs):
        original_init(self, *args, **kwargs)
        _state(self)

    setattr(replacement, _FAST_FLAG, True)
    replacement.__wrapped__ = original
    replacement.__name__ = replacement.__qualname__ = name
    __init__.__wrapped__ = original_init
    setattr(reader_class, name, replacement)
    reader_class.__init__ = __init__
    logger.info("PocketDP3's numeric dataset reader is on (POCKETDP3_FAST_LOADER=0 keeps LeRobot's)")
    return True


def disable() -> None:
    """Puts LeRobot's own reader back (readers built meanwhile keep a harmless marker)."""
    if not is_enabled():
        return
    reader_class = _reader_module().DatasetReader
    name = patched_method()
    setattr(reader_class, name, getattr(reader_class, name).__wrapped__)
    reader_class.__init__ = reader_class.__init__.__wrapped__
