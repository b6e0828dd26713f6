"""Render-camera frames of the episodes chosen for a video, carried next to the observations.

:class:`RecordFrames` wraps a task's gymnasium env: an episode reset with
``options={"record": True}`` puts the render camera (:func:`~recat_rl.envs.camera.render_image`,
``[size, size, 3]`` uint8, ``size`` independent of the policy's ``image_size``) in
``info["video_frame"]`` after the reset and after every step; any other episode puts ``None``
there and renders nothing, so only the recorded episodes pay for the rendering.
:class:`FrameInfoReader` writes that entry to the TorchRL tensordict as non-tensor data
(``"video_frame"``): a ``ParallelEnv`` sends it through its pipes instead of a shared buffer,
so an episode without a video moves no pixels. :func:`recat_rl.envs.make_env` builds both with
``video_size``.

Examples:
    >>> import gymnasium as gym
    >>> import recat_rl.envs
    >>> task = gym.make("recat_rl/PickPlace-v0", image_size=16, disable_env_checker=True)
    >>> env = RecordFrames(task, size=64)
    >>> _, info = env.reset(seed=0, options={"record": True})
    >>> info[VIDEO_FRAME].shape, info[VIDEO_FRAME].dtype
    ((64, 64, 3), dtype('uint8'))
    >>> _, info = env.reset(seed=1)
    >>> info[VIDEO_FRAME] is None
    True
    >>> env.close()
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
from tensordict import TensorDictBase
from torchrl.data import Composite, NonTensor
from torchrl.envs.gym_like import BaseInfoDictReader

from recat_rl.envs.camera import render_image

VIDEO_FRAME = "video_frame"
"""the key of the render-camera frame in ``info`` and in the tensordict"""
VIDEO_SIZES = (16, 1024)
"""the range of video frame sizes (px)"""


def check_video_size(size: Any) -> int:
    """``size`` if it is an int in :data:`VIDEO_SIZES`, else a ``ValueError`` naming it.

    Examples:
        >>> check_video_size(256)
        256
        >>> check_video_size(8)
        Traceback (most recent call last):
        ...
        ValueError: video_size: expected an int in [16, 1024] px, got 8
    """
    low, high = VIDEO_SIZES
    if isinstance(size, bool) or not isinstance(size, int) or not low <= size <= high:
        raise ValueError(f"video_size: expected an int in [{low}, {high}] px, got {size!r}")
    return size


class RecordFrames(gym.Wrapper):
    """The render camera of recorded episodes in ``info["video_frame"]`` (module docstring)."""

    def __init__(self, env: gym.Env, size: int) -> None:
        super().__init__(env)
        self.size = check_video_size(size)
        self.recording = False

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        options = dict(options or {})
        self.recording = bool(options.pop("record", False))
        obs, info = self.env.reset(seed=seed, options=options)
        return obs, self._with_frame(info)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward, terminated, truncated, self._with_frame(info)

    def _with_frame(self, info: dict[str, Any]) -> dict[str, Any]:
        frame = None
        if self.recording:
            frame = render_image(self.env.unwrapped.client, self.size).transpose(1, 2, 0)
        return {**info, VIDEO_FRAME: frame}


class FrameInfoReader(BaseInfoDictReader):
    """Writes ``info["video_frame"]`` (an array or ``None``) as non-tensor data.

    Examples:
        >>> from recat_rl.envs import make_env
        >>> env = make_env("pick_place", image_size=16, render_images=False, video_size=32)
        >>> env.reset(seed=0, options={"record": True})[VIDEO_FRAME].shape
        (32, 32, 3)
        >>> env.reset(seed=0)[VIDEO_FRAME] is None
        True
        >>> env.close()
    """

    def __call__(self, info_dict: dict[str, Any], tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set_non_tensor(VIDEO_FRAME, info_dict[VIDEO_FRAME])
        return tensordict

    @property
    def info_spec(self) -> Composite:
        return Composite({VIDEO_FRAME: NonTensor(shape=())})
