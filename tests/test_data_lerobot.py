"""LeRobot v3: export demonstrations, read them back offline through LeRobotExperienceReplay."""

import json
import os
import subprocess
import sys

import pytest
import torch

# the optional `lerobot` extra (pip install -e ".[lerobot]"), installed by the README and CI
pytest.importorskip("datasets", reason="needs the lerobot extra: datasets")
pytest.importorskip("huggingface_hub", reason="needs the lerobot extra: huggingface_hub")

from recat_rl.data.collect import CollectConfig, collect
from recat_rl.data.episodes import merged_storage
from recat_rl.data.lerobot import export_lerobot_v3, install_snapshot

READER = """
import json, sys, torch
from recat_rl.data.lerobot import load_lerobot
rb = load_lerobot("local/panda", root=sys.argv[1], batch_size=24, slice_len=12,
                  camera_map={"side": "side", "wrist": "wrist"})
s = rb.sample()
torch.save({k: s.get(k) for k in [("observation", "image", "side"), ("observation", "state"),
            "action", "episode", "frame", "is_init", ("next", "observation", "image", "side")]},
           sys.argv[2])
print(json.dumps({"len": len(rb), "text": s[0]["language_instruction"]}))
"""


def test_lerobot_v3_roundtrip_offline(tmp_path):
    demos = tmp_path / "demos"
    collect(
        CollectConfig(task="pick_place", episodes=2, out=str(demos), image_size=16, progress=False)
    )
    snapshot = export_lerobot_v3(demos, tmp_path / "snapshot")
    assert json.loads((snapshot / "meta" / "info.json").read_text())["codebase_version"] == "v3.0"
    install_snapshot(snapshot, "local/panda", tmp_path / "hub")
    env = {
        **os.environ,
        "HF_HUB_OFFLINE": "1",
        "HF_HUB_CACHE": str(tmp_path / "hub"),
        "HF_DATASETS_CACHE": str(tmp_path / "hf_datasets"),
    }
    out = tmp_path / "sample.pt"
    proc = subprocess.run(
        [sys.executable, "-c", READER, str(tmp_path / "torchrl"), str(out)],
        env=env,
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    storage = merged_storage(demos)
    original = storage.get(torch.arange(len(storage)))
    assert summary["len"] == len(storage)
    assert summary["text"] == "put the blue cube on the green target"

    sample = torch.load(out, weights_only=False)
    frame = sample["frame"]
    rows = [
        int(torch.nonzero((original["episode"] == e) & (original["step_count"][:, 0] == f + 1))[0])
        for e, f in zip(sample["episode"].tolist(), frame.tolist(), strict=True)
    ]
    assert torch.equal(sample["action"], original["action"][rows])
    assert torch.equal(sample["observation", "state"], original["observation", "state"][rows])
    assert torch.equal(
        sample["observation", "image", "side"], original["observation", "image", "side"][rows]
    )
    assert torch.equal(sample["is_init"][:, 0], frame == 0)
    nxt = sample["next", "observation", "image", "side"].view(2, 12, 3, 16, 16)
    now = sample["observation", "image", "side"].view(2, 12, 3, 16, 16)
    assert torch.equal(nxt[:, :-1], now[:, 1:])
