"""Choosing the SAPIEN render device and backends before ManiSkill is imported.

SAPIEN needs a Vulkan device even for state observations. On a machine without a GPU the
device is Mesa's lavapipe (a CPU Vulkan driver, Mesa 24 or newer: ``scripts/install_lavapipe.sh``
installs it). :func:`configure_vulkan` points the Vulkan loader at the lavapipe ICD
(``VK_ICD_FILENAMES``) when no CUDA device is visible and the variable is unset, so that no
other (older or broken) ICD is picked; it must run before ``sapien`` is imported.

:func:`backends` picks ManiSkill's ``(sim_backend, render_backend)`` for a torch device:
``physx_cuda`` / ``sapien_cuda`` on CUDA, else ``physx_cpu`` / ``sapien_cpu``. ManiSkill
3.0.1 maps ``"sapien_cpu"`` to ``sapien.Device("cpu")``, which selects the lavapipe device
(it is a CPU-type Vulkan device), so no device string with a colon (``"pci:0"``, which
ManiSkill 3.0.1 splits at the colon) is needed.

Examples:
    >>> backends("cpu")
    ('physx_cpu', 'sapien_cpu')
    >>> backends("cuda:1")
    ('physx_cuda:1', 'sapien_cuda:1')
"""

from __future__ import annotations

import glob
import os

import torch

ICD_GLOB = "/usr/share/vulkan/icd.d/lvp_icd*.json"


def lavapipe_icd() -> str | None:
    """The path of the lavapipe ICD json, or ``None`` when lavapipe is not installed."""
    found = sorted(glob.glob(ICD_GLOB))
    return found[0] if found else None


def configure_vulkan() -> None:
    """Select lavapipe for SAPIEN on a machine without CUDA (see the module docstring)."""
    if "VK_ICD_FILENAMES" in os.environ or torch.cuda.is_available():
        return
    icd = lavapipe_icd()
    if icd is not None:
        os.environ["VK_ICD_FILENAMES"] = icd


def backends(device: str | torch.device) -> tuple[str, str]:
    """ManiSkill's ``(sim_backend, render_backend)`` for simulating on ``device``."""
    device = torch.device(device)
    if device.type == "cuda":
        suffix = "" if device.index is None else f":{device.index}"
        return f"physx_cuda{suffix}", f"sapien_cuda{suffix}"
    if device.type != "cpu":
        raise ValueError(f"device: expected 'cpu' or a CUDA device, got {str(device)!r}")
    return "physx_cpu", "sapien_cpu"
