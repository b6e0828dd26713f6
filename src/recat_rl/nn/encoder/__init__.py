"""Blocks of the observation encoder: vision and text backbones (:mod:`.backbones`), LoRA and
freezing (:mod:`.lora`), the language-conditioned token compressor (:mod:`.compressor`) and the
frame encoder (:mod:`.frame_encoder`)."""
