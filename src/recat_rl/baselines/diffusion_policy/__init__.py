"""Diffusion Policy (Chi et al. 2023), the paper's DP / DP-H baseline: a ResNet-18 per camera
(:mod:`.resnet`), a FiLM-conditioned 1-D U-Net (:mod:`.unet1d`), DDPM training and DDIM sampling
(:mod:`.decoder`), as a chunked TorchRL policy (:mod:`.policy`)."""
