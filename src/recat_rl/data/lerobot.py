"""LeRobot v3 datasets in the demonstrations' layout, through TorchRL's ``LeRobotExperienceReplay``.

:func:`load_lerobot` reads a LeRobot dataset (hub id; downloaded, or found in the local Hugging
Face cache with ``HF_HUB_OFFLINE=1``) with ``LeRobotExperienceReplay`` (which needs the
``datasets`` and ``huggingface_hub`` packages, not ``lerobot``) and returns it as a
``TensorDictReplayBuffer`` with a ``SliceSampler`` on ``"episode"`` in the layout of
:func:`recat_rl.data.load_demonstrations`: ``("observation", "image", <camera>)`` uint8
``[3, H, W]`` (LeRobot image features decode to ``[H, W, 3]`` and are permuted), cameras renamed
by ``camera_map`` (e.g. ``{"exterior_image_1_left": "side", "wrist_image_left": "wrist"}``),
``("observation", "state")``, ``"action"``, ``"language_instruction"``, ``"is_init"``
(``frame == 0``), and ``("next", "observation", ...)`` rebuilt from the following row
(TorchRL's ``rehydrate=True``). Video-backed datasets (MP4 frames) additionally need
``torchcodec`` to decode frames on sampling.

:func:`export_lerobot_v3` writes collected demonstrations as an image-based LeRobot v3 snapshot
(``meta/info.json``, ``meta/tasks.parquet``, ``meta/episodes/...``, ``data/...``), and
:func:`install_snapshot` places a snapshot folder into a Hugging Face hub cache, so that a
LeRobot dataset can be built, cached and read back entirely offline.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> td = TensorDict({("observation", "image", "side"): torch.zeros(2, 8, 8, 3, dtype=torch.uint8),
    ...                  "frame": torch.tensor([0, 1])}, [2])
    >>> out = LeRobotToVLA(["side"])(td)
    >>> out["observation", "image", "side"].shape, out["is_init"][:, 0].tolist()
    (torch.Size([2, 3, 8, 8]), [True, False])
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import torch
from tensordict import TensorDictBase
from torchrl.data import SliceSampler
from torchrl.data.datasets import LeRobotExperienceReplay
from torchrl.envs.transforms import Transform

from recat_rl.data.episodes import merged_storage

CHUNK = "chunk-000/file-000.parquet"


class LeRobotToVLA(Transform):
    """Per-sample mapping of a LeRobot batch to the demonstrations' layout (see the module doc)."""

    def __init__(self, cameras: list[str]) -> None:
        super().__init__(in_keys=[], out_keys=[])
        self.cameras = cameras

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        for cam in self.cameras:
            for prefix in ((), ("next",)):
                key = (*prefix, "observation", "image", cam)
                image = td.get(key, None)
                if (
                    image is not None
                    and image.shape[-1] in (1, 3)
                    and image.shape[-3] not in (1, 3)
                ):
                    td.set(key, image.movedim(-1, -3).contiguous())
        if "frame" in td.keys():
            td.set("is_init", (td.get("frame") == 0).unsqueeze(-1))
        return td


def load_lerobot(
    repo_id: str,
    *,
    root: str | os.PathLike | None = None,
    download: bool = True,
    camera_map: dict[str, str] | None = None,
    batch_size: int | None = None,
    slice_len: int | None = None,
    num_slices: int | None = None,
    strict_length: bool = False,
) -> LeRobotExperienceReplay:
    """A LeRobot dataset as a replay buffer in the demonstrations' layout (see the module doc).

    ``root`` is TorchRL's conversion cache (the memory-mapped copy). With neither ``slice_len``
    nor ``num_slices``, slices default to 32 steps.
    """
    if slice_len is None and num_slices is None:
        slice_len = 32
    key_map = {
        f"observation.images.{src}": ("observation", "image", dst)
        for src, dst in (camera_map or {}).items()
    }
    probe = LeRobotExperienceReplay(repo_id, root=root, download=download, key_map=key_map)
    images = probe.storage.get(slice(0, 1)).get(("observation", "image"), None)
    cameras = sorted(images.keys()) if images is not None else []
    sampler = SliceSampler(
        slice_len=slice_len, num_slices=num_slices, traj_key="episode", strict_length=strict_length
    )
    return LeRobotExperienceReplay(
        repo_id,
        root=root,
        download=False,
        key_map=key_map,
        sampler=sampler,
        batch_size=batch_size,
        rehydrate=True,
        transform=LeRobotToVLA(cameras),
    )


def export_lerobot_v3(dataset: str | os.PathLike, folder: str | os.PathLike, fps: int = 15) -> Path:
    """Write the demonstrations of ``dataset`` (a collection folder) as a LeRobot v3 snapshot."""
    from datasets import Dataset, Features, Image, Sequence, Value

    data = merged_storage(dataset)
    td = data.get(torch.arange(len(data)))
    folder = Path(folder)
    shutil.rmtree(folder, ignore_errors=True)
    (folder / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
    (folder / "data" / "chunk-000").mkdir(parents=True)
    episode = td["episode"]
    frame = td["step_count"][:, 0] - 1
    texts = list(td["language_instruction"])
    tasks = sorted(set(texts))
    cams = sorted(td["observation", "image"].keys())
    columns = {
        "observation.state": td["observation", "state"].tolist(),
        "action": td["action"].tolist(),
        "episode_index": episode.tolist(),
        "frame_index": frame.tolist(),
        "index": list(range(td.shape[0])),
        "timestamp": (frame.double() / fps).tolist(),
        "task_index": [tasks.index(t) for t in texts],
        "next.done": td["next", "done"][:, 0].tolist(),
    }
    features = {
        "observation.state": Sequence(Value("float32")),
        "action": Sequence(Value("float32")),
        "episode_index": Value("int64"),
        "frame_index": Value("int64"),
        "index": Value("int64"),
        "timestamp": Value("float32"),
        "task_index": Value("int64"),
        "next.done": Value("bool"),
    }
    for cam in cams:
        frames = td["observation", "image", cam].permute(0, 2, 3, 1).numpy()
        columns[f"observation.images.{cam}"] = list(frames)
        features[f"observation.images.{cam}"] = Image()
    Dataset.from_dict(columns, features=Features(features)).to_parquet(folder / "data" / CHUNK)
    Dataset.from_dict({"task_index": list(range(len(tasks))), "task": tasks}).to_parquet(
        folder / "meta" / "tasks.parquet"
    )
    ids, lengths = torch.unique_consecutive(episode, return_counts=True)
    Dataset.from_dict({"episode_index": ids.tolist(), "length": lengths.tolist()}).to_parquet(
        folder / "meta" / "episodes" / CHUNK
    )
    size = td["observation", "image", cams[0]].shape[-1] if cams else 0
    info = {
        "codebase_version": "v3.0",
        "robot_type": "panda",
        "fps": fps,
        "total_episodes": len(ids),
        "total_frames": td.shape[0],
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "features": {
            "observation.state": {"dtype": "float32", "shape": [8]},
            "action": {"dtype": "float32", "shape": [8]},
            **{
                f"observation.images.{c}": {"dtype": "image", "shape": [size, size, 3]}
                for c in cams
            },
        },
    }
    (folder / "meta" / "info.json").write_text(json.dumps(info, indent=1))
    return folder


def install_snapshot(folder: str | os.PathLike, repo_id: str, hub_cache: str | os.PathLike) -> Path:
    """Copy a snapshot folder into a Hugging Face hub cache as dataset ``repo_id``.

    ``huggingface_hub.snapshot_download(repo_id, repo_type="dataset")`` then finds it with
    ``HF_HUB_CACHE=hub_cache`` and ``HF_HUB_OFFLINE=1`` (no network).
    """
    if repo_id.count("/") != 1:
        raise ValueError(f"repo_id: expected 'owner/name', got {repo_id!r}")
    repo = Path(hub_cache) / ("datasets--" + repo_id.replace("/", "--"))
    revision = "0" * 40
    (repo / "refs").mkdir(parents=True, exist_ok=True)
    (repo / "refs" / "main").write_text(revision)
    target = repo / "snapshots" / revision
    shutil.rmtree(target, ignore_errors=True)
    shutil.copytree(folder, target)
    return target
