"""``CueRecallEnv``: the smallest POMDP that needs memory, as a TorchRL ``EnvBase``.

At the first step the observation shows a cue (one of ``num_cues``, one-hot); afterwards it
shows nothing but zeros, until the last step raises a query flag. The action taken at the query
step (one-hot over the cues) is rewarded with 1 if it names the cue, 0 otherwise; every other
step has reward 0. Episode lengths are drawn uniformly from ``[min_length, max_length]``, so
envs in a batch reset at different steps.

Observation ``[num_cues + 1]``: ``[cue one-hot (t = 0 only), query flag]``. A memoryless policy
scores ``1 / num_cues`` in expectation; a policy that remembers the cue scores 1.

Examples:
    >>> from torchrl.envs.utils import check_env_specs
    >>> env = CueRecallEnv(num_cues=3, min_length=4, max_length=6, seed=0)
    >>> check_env_specs(env)
    >>> env.rollout(10)["next", "reward"].sum() <= 1
    tensor(True)
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Composite, OneHot, Unbounded
from torchrl.envs import EnvBase


class CueRecallEnv(EnvBase):
    """Recall the cue shown at ``t = 0`` when queried at the episode's last step."""

    def __init__(
        self,
        num_cues: int = 2,
        min_length: int = 6,
        max_length: int = 10,
        seed: int | None = None,
        device: torch.device | str = "cpu",
    ) -> None:
        if num_cues < 2:
            raise ValueError(f"num_cues: expected >= 2, got {num_cues}")
        if not 2 <= min_length <= max_length:
            raise ValueError(
                f"min_length/max_length: expected 2 <= min_length <= max_length, "
                f"got {min_length}, {max_length}"
            )
        super().__init__(device=device, batch_size=torch.Size([]))
        self.num_cues, self.min_length, self.max_length = num_cues, min_length, max_length
        self.observation_spec = Composite(
            observation=Unbounded(shape=(num_cues + 1,), dtype=torch.float32, device=device),
            shape=(),
        )
        self.action_spec = OneHot(num_cues, device=device)
        self.reward_spec = Unbounded(shape=(1,), device=device)
        self._gen = torch.Generator()
        self._set_seed(seed)
        self._cue, self._length, self._t = 0, min_length, 0

    def _observation(self) -> torch.Tensor:
        obs = torch.zeros(self.num_cues + 1, device=self.device)
        if self._t == 0:
            obs[self._cue] = 1.0
        if self._t == self._length - 1:
            obs[-1] = 1.0
        return obs

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        self._cue = int(torch.randint(self.num_cues, (), generator=self._gen))
        self._length = int(
            torch.randint(self.min_length, self.max_length + 1, (), generator=self._gen)
        )
        self._t = 0
        return TensorDict({"observation": self._observation()}, batch_size=[], device=self.device)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action")
        queried = self._t == self._length - 1
        correct = int(action.float().argmax(-1)) == self._cue
        reward = torch.tensor([float(queried and correct)], device=self.device)
        self._t += 1
        done = torch.tensor([queried], device=self.device)
        return TensorDict(
            {
                "observation": self._observation(),
                "reward": reward,
                "done": done,
                "terminated": done,
            },
            batch_size=[],
            device=self.device,
        )

    def _set_seed(self, seed: int | None) -> None:
        self._gen.manual_seed(
            int(torch.empty((), dtype=torch.int64).random_()) if seed is None else seed
        )
