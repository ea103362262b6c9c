"""Replaces the Hugging Face Hub client's network calls with a local folder, for subprocess tests.

The Hub's servers cannot exist in tests, so `HfApi.create_repo`, `HfApi.upload_folder` and the model-card
YAML validation (a POST to the Hub) are replaced; everything else (lerobot-train, the policy's
`push_model_to_hub`, the processors' `push_to_hub`, the model-card template) runs for real. Active only
when POCKETDP3_HUB_STUB_DIR is set; each uploaded folder is copied to $POCKETDP3_HUB_STUB_DIR/<repo_id>/.
"""

import fnmatch
import os
import shutil
from pathlib import Path
from types import SimpleNamespace

_STUB_DIR = os.environ.get("POCKETDP3_HUB_STUB_DIR")

if _STUB_DIR:
    import huggingface_hub
    from huggingface_hub import repocard

    def _create_repo(self, repo_id, *args, **kwargs):
        (Path(_STUB_DIR) / repo_id).mkdir(parents=True, exist_ok=True)
        return SimpleNamespace(repo_id=repo_id, url=f"stub://{repo_id}")

    def _upload_folder(self, *, repo_id, folder_path, allow_patterns=None, ignore_patterns=None, **kwargs):
        dest = Path(_STUB_DIR) / repo_id
        for src in Path(folder_path).rglob("*"):
            rel = src.relative_to(folder_path).as_posix()
            if not src.is_file():
                continue
            if allow_patterns and not any(fnmatch.fnmatch(rel, p) for p in allow_patterns):
                continue
            if ignore_patterns and any(fnmatch.fnmatch(rel, p) for p in ignore_patterns):
                continue
            (dest / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / rel)
        return SimpleNamespace(repo_url=SimpleNamespace(url=f"stub://{repo_id}"), oid="stub")

    huggingface_hub.HfApi.create_repo = _create_repo
    huggingface_hub.HfApi.upload_folder = _upload_folder
    repocard.RepoCard.validate = lambda self, repo_type=None: None
