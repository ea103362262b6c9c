"""Frozen copies of the package's speed-relevant modules as they were before issue 12 (commit 8f0f516).

The speed benchmarks run these side by side with the current code in the same process, on the same weights,
so every speed-up is a ratio against the implementation it replaced:

* :mod:`benchmarks.baseline.modeling_pocketdp3_today`: the network, loss and sampler (``PocketDP3Policy`` of
  that commit; it loads the same state dict as today's policy);
* :mod:`benchmarks.baseline.pointcloud_today`: the depth -> point-cloud stages;
* :mod:`benchmarks.baseline.metaworld_today`: the MetaWorld env's render and point-cloud methods.

Do not edit them except to keep them importable.
"""
