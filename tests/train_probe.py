"""Run as a script: LeRobot's own ``lerobot-train`` entry point, in this process, then a JSON line saying which dataset
reader and ``LeRobotDataset.save_episode`` the run had.

Usage: ``python train_probe.py --policy.type=act ...`` (lerobot-train's arguments). LeRobot's ``main`` imports the
installed plugins itself, as the ``lerobot-train`` command does; this file imports none of them.
"""

import json
import sys

from lerobot.datasets.dataset_reader import DatasetReader
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.scripts.lerobot_train import main

# The reader's entry point that a data-loading speed-up would replace: get_items (LeRobot 0.7) or _query_hf_dataset.
READER_METHOD = "get_items" if hasattr(DatasetReader, "get_items") else "_query_hf_dataset"
WATCHED = {
    "DatasetReader._query_hf_dataset": (DatasetReader, "_query_hf_dataset"),
    f"DatasetReader.{READER_METHOD}": (DatasetReader, READER_METHOD),
    "DatasetReader.__init__": (DatasetReader, "__init__"),
    "LeRobotDataset.save_episode": (LeRobotDataset, "save_episode"),
}

if __name__ == "__main__":
    lerobots = {name: vars(cls)[attr] for name, (cls, attr) in WATCHED.items()}
    sys.argv = ["lerobot-train", *sys.argv[1:]]
    main()
    report = {
        "plugin_imported": "lerobot_pocketdp3" in sys.modules,
        "lerobots_own": {name: vars(cls)[attr] is lerobots[name] for name, (cls, attr) in WATCHED.items()},
        "reader": getattr(vars(DatasetReader)[READER_METHOD], "__module__", None),
    }
    print("TRAIN_PROBE " + json.dumps(report))
