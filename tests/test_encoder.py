"""The observation encoder: shapes, conditioning, frame independence, frozen backbones + LoRA,
pretrained loading from disk, the instruction cache, and bad input."""

from __future__ import annotations

import pytest
import torch
from tensordict import NonTensorStack, TensorDict

from recat_rl import keys
from recat_rl.modules.encoder import ObservationEncoder
from recat_rl.nn.encoder.compressor import TokenCompressor
from recat_rl.nn.encoder.frame_encoder import FrameEncoder

TINY = dict(
    width=32,
    image_size=32,
    grid=4,
    num_global=3,
    window=2,
    num_heads=2,
    text_width=32,
    text_layers=1,
    text_heads=2,
    max_instruction_length=40,
    mixer_options={"mamba2": {"d_state": 8, "head_dim": 16, "chunk_size": 8}},
)
ATOL = 1e-5


def tiny(cameras=("side", "wrist"), state_dim=3, **kw) -> ObservationEncoder:
    torch.manual_seed(0)
    return ObservationEncoder.from_preset(
        "small", cameras=cameras, state_dim=state_dim, **{**TINY, **kw}
    )


def frames(batch, cameras=("side", "wrist"), size=32, state_dim=3, text="pick up the cube", seed=0):
    g = torch.Generator().manual_seed(seed)
    td = TensorDict(
        {keys.STATE: torch.randn(*batch, state_dim, generator=g)}, batch_size=list(batch)
    )
    for cam in cameras:
        img = torch.randint(0, 256, (*batch, 3, size, size), generator=g, dtype=torch.uint8)
        td.set(keys.image(cam), img)
    td.set(keys.INSTRUCTION, text)
    return td


@pytest.fixture(scope="module")
def enc() -> ObservationEncoder:
    return tiny().eval()


# -- shapes -----------------------------------------------------------------------------------
@pytest.mark.parametrize("cameras", [("side",), ("side", "wrist")])
@pytest.mark.parametrize("batch", [(3,), (2, 4)])
def test_shapes(cameras, batch):
    e = tiny(cameras).eval()
    out = e(frames(batch, cameras))
    assert out[keys.Z].shape == (*batch, 32)
    assert torch.isfinite(out[keys.Z]).all()
    assert e.in_keys == [*(keys.image(c) for c in cameras), keys.STATE, keys.INSTRUCTION]
    assert e.out_keys == [keys.Z]


def test_small_preset_and_float_images():
    e = ObservationEncoder.from_preset("small", cameras=("side", "wrist"), state_dim=8).eval()
    td = frames((2,), size=64, state_dim=8)
    z_uint8 = e(td.clone())[keys.Z]
    for cam in ("side", "wrist"):
        td.set(keys.image(cam), td.get(keys.image(cam)).float() / 255)
    z_float = e(td)[keys.Z]
    assert z_uint8.shape == (2, 128)
    torch.testing.assert_close(z_float, z_uint8, atol=ATOL, rtol=0)
    assert e.compressor.num_tokens == 16 and e.frame_encoder.pattern[3] == "bidirectional"


def test_paper_preset_structure():
    with torch.device("meta"):
        e = ObservationEncoder.from_preset("paper", cameras=("side", "wrist"), state_dim=8)
    assert e.image_size == 224 and e.vision.grid == 16 and e.out_dim == 768
    assert e.compressor.num_tokens == 80
    assert e.frame_encoder.pattern == ("mamba2",) * 3 + ("bidirectional",) + ("mamba2",) * 2
    total, trainable = e.num_parameters()
    assert total == trainable == sum(p.numel() for p in e.parameters())


@pytest.mark.parametrize("pattern", ["transformer", "ssm"])
def test_encoder_ablation_patterns(pattern):
    e = tiny(pattern=pattern).eval()
    assert len(e.frame_encoder.pattern) == 6
    assert e(frames((2,)))[keys.Z].shape == (2, 32)


# -- what z depends on --------------------------------------------------------------------------
def test_instruction_changes_z(enc):
    with torch.no_grad():
        a = enc(frames((2,), text="pick up the cube"))[keys.Z]
        b = enc(frames((2,), text="open the drawer"))[keys.Z]
        a2 = enc(frames((2,), text="pick up the cube"))[keys.Z]
    assert (a - b).abs().max() > 1e-3
    torch.testing.assert_close(a, a2, atol=ATOL, rtol=0)


def test_frames_are_independent(enc):
    """[B, T] folds time into the batch: every frame's z equals that frame encoded alone, so
    nothing leaks from earlier frames or from other instructions in the batch."""
    td = frames((2, 3))
    td.set(
        keys.INSTRUCTION,
        NonTensorStack(
            NonTensorStack("pick", "pick up the cube", "go"),
            NonTensorStack("open the top drawer slowly", "pick", "go"),
            batch_size=[2, 3],
        ),
    )
    with torch.no_grad():
        z = enc(td.clone())[keys.Z]
        for b in range(2):
            for t in range(3):
                alone = enc(td[b, t].unsqueeze(0).clone())[keys.Z][0]
                torch.testing.assert_close(z[b, t], alone, atol=ATOL, rtol=0)


def test_same_frame_same_z_whatever_came_before(enc):
    x = frames((1,), seed=1)
    with torch.no_grad():
        enc(frames((1,), seed=2))
        after_a = enc(x.clone())[keys.Z]
        enc(frames((1,), seed=3, text="something else entirely"))
        after_b = enc(x.clone())[keys.Z]
    assert torch.equal(after_a, after_b)


# -- frozen backbones, LoRA, parameter counts ------------------------------------------------------
def _grads_after_backward(e: ObservationEncoder):
    e.train()
    e(frames((2,)))[keys.Z].square().sum().backward()
    return {n: p.grad for n, p in e.named_parameters() if p.requires_grad}


def test_frozen_backbones_only_lora_compressor_frame_encoder_train():
    e = tiny(freeze_vision=True, freeze_text=True, vision_lora_rank=4, text_lora_rank=2)
    grads = _grads_after_backward(e)
    for name, p in e.named_parameters():
        in_backbone = name.startswith(("vision.", "text."))
        assert p.requires_grad == (not in_backbone or "lora_" in name), name
        assert (p.grad is None) == (not p.requires_grad), name
    assert all(g is not None for g in grads.values())
    for part in ("vision.", "text.", "compressor.", "frame_encoder."):
        assert any(g.abs().sum() > 0 for n, g in grads.items() if n.startswith(part)), part
    assert e.vision.training is False and e.text.training is False  # frozen: eval mode
    total, trainable = e.num_parameters()
    assert trainable == sum(g.numel() for g in grads.values())
    assert total == sum(p.numel() for p in e.parameters()) and trainable < total


def test_frozen_without_lora_trains_nothing_in_backbones():
    e = tiny(freeze_vision=True, freeze_text=True, vision_lora_rank=0, text_lora_rank=0)
    _grads_after_backward(e)
    backbone = [p for n, p in e.named_parameters() if n.startswith(("vision.", "text."))]
    assert all(not p.requires_grad and p.grad is None for p in backbone)
    total, trainable = e.num_parameters()
    assert total - trainable == sum(p.numel() for p in backbone)


def test_trainable_builtin_backbones_get_gradients():
    e = tiny()
    grads = _grads_after_backward(e)
    assert e.num_parameters()[0] == e.num_parameters()[1]
    assert grads["vision.patch.weight"].abs().sum() > 0
    assert grads["text.embed.weight"].abs().sum() > 0


# -- pretrained backbones from disk ----------------------------------------------------------------
@pytest.fixture(scope="module")
def pretrained_dirs(tmp_path_factory):
    import transformers  # a core dependency (with peft): this path must run, never skip
    from tokenizers import Tokenizer, models, pre_tokenizers, processors

    root = tmp_path_factory.mktemp("pretrained")
    torch.manual_seed(0)
    vision_cfg = transformers.SiglipVisionConfig(
        hidden_size=24, intermediate_size=48, num_hidden_layers=1, num_attention_heads=2,
        image_size=32, patch_size=8,
    )  # fmt: skip
    transformers.SiglipVisionModel(vision_cfg).save_pretrained(root / "siglip")
    clip_cfg = transformers.CLIPVisionConfig(
        hidden_size=24, intermediate_size=48, num_hidden_layers=1, num_attention_heads=2,
        image_size=32, patch_size=8,
    )  # fmt: skip
    transformers.CLIPVisionModel(clip_cfg).save_pretrained(root / "clip")
    t5_cfg = transformers.T5Config(
        vocab_size=16, d_model=24, d_kv=12, d_ff=48, num_layers=1, num_heads=2
    )
    transformers.T5EncoderModel(t5_cfg).save_pretrained(root / "t5")
    words = ["<pad>", "</s>", "<unk>", "pick", "up", "the", "cube", "open", "drawer"]
    tok = Tokenizer(models.WordLevel({w: i for i, w in enumerate(words)}, unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.Whitespace()
    tok.post_processor = processors.TemplateProcessing(
        single="$A </s>", special_tokens=[("</s>", 1)]
    )
    transformers.PreTrainedTokenizerFast(
        tokenizer_object=tok, pad_token="<pad>", eos_token="</s>", unk_token="<unk>"
    ).save_pretrained(root / "t5")
    return root


@pytest.mark.parametrize("vision", ["siglip", "clip"])
def test_pretrained_backbones_load_from_disk(pretrained_dirs, vision):
    e = tiny(
        vision_backbone=str(pretrained_dirs / vision), text_backbone=str(pretrained_dirs / "t5")
    )
    assert type(e.vision).__name__ == "PretrainedVision" and e.vision.grid == 4
    assert type(e.text).__name__ == "PretrainedText"
    assert e.vision_frozen and e.text_frozen  # pretrained: frozen + LoRA by default
    ranks = {p.shape[0] for n, p in e.named_parameters() if "lora_A" in n}
    assert ranks == {16, 8}
    grads = _grads_after_backward(e)
    assert all(n.startswith(("vision.", "text.")) <= ("lora_" in n) for n in grads)
    assert any(n.startswith("vision.") and g.abs().sum() > 0 for n, g in grads.items())
    e.eval()
    with torch.no_grad():
        a = e(frames((2,), text="pick up the cube"))[keys.Z]
        b = e(frames((2,), text="open the drawer"))[keys.Z]
    assert a.shape == (2, 32) and (a - b).abs().max() > 1e-4


def test_pretrained_backbone_by_name_from_the_package_cache(pretrained_dirs, monkeypatch):
    monkeypatch.setenv("RECAT_RL_CACHE", str(pretrained_dirs))
    e = tiny(vision_backbone="siglip", text_backbone="t5", vision_lora_rank=0, text_lora_rank=0)
    assert e.num_parameters()[1] < e.num_parameters()[0]
    assert e(frames((1,)))[keys.Z].shape == (1, 32)


def test_missing_pretrained_path_names_it(tmp_path):
    missing = tmp_path / "no_such_model"
    with pytest.raises(FileNotFoundError, match="no_such_model"):
        tiny(vision_backbone=str(missing))
    with pytest.raises(FileNotFoundError, match="no_such_model"):
        tiny(text_backbone=str(missing))


# -- the instruction cache -------------------------------------------------------------------------
def test_cache_with_frozen_text_is_used_and_exact():
    e = tiny(freeze_text=True, text_lora_rank=0).train()
    td = frames((2, 2))
    z1 = e(td.clone())[keys.Z]  # grad enabled, train mode: the frozen text path still caches
    assert list(e._cache) == ["pick up the cube"]
    z2 = e(td.clone())[keys.Z]
    torch.testing.assert_close(z1, z2, atol=0, rtol=0)
    z1.sum().backward()  # the cached features carry no graph of their own


def test_cache_is_invalidated_when_trainable_text_weights_change():
    e = tiny().eval()  # built-in text: trainable
    fresh = tiny(text_cache_size=0).eval()
    td = frames((2,))
    with torch.no_grad():
        before = e(td.clone())[keys.Z]
        assert len(e._cache) == 1  # no grad + eval: cached
        e.text.embed.weight.add_(torch.randn_like(e.text.embed.weight))  # like an optimizer step
        after = e(td.clone())[keys.Z]
        fresh.load_state_dict(e.state_dict())
        expected = fresh(td.clone())[keys.Z]
    assert (after - before).abs().max() > 1e-4
    torch.testing.assert_close(after, expected, atol=ATOL, rtol=0)
    e.train()
    z = e(td.clone())[keys.Z]  # grad enabled + trainable text: recomputed, gradients flow
    z.sum().backward()
    assert e.text.embed.weight.grad.abs().sum() > 0


# -- bad input ---------------------------------------------------------------------------------
def _raises(e, td, match):
    with pytest.raises(ValueError, match=match):
        e(td)


def test_bad_images(enc):
    td = frames((2,))
    del td[keys.image("wrist")]
    _raises(enc, td, r"wrist.*missing.*\[\*B=\[2\], 3, 32, 32\]")
    td = frames((2,))
    td.set(keys.image("side"), torch.zeros(2, 3, 16, 16, dtype=torch.uint8))
    _raises(enc, td, r"side.*expected a camera image of shape.*3, 32, 32.*got \(2, 3, 16, 16\)")
    td = frames((2,))
    td.set(keys.image("side"), torch.zeros(2, 3, 32, 32, dtype=torch.int64))
    _raises(enc, td, r"side.*dtype uint8")
    td = frames((2,))
    td.set(keys.image("side"), torch.full((2, 3, 32, 32), 255.0))
    _raises(enc, td, r"side.*\[0, 1\]")


def test_bad_state(enc):
    td = frames((2,))
    td.set(keys.STATE, torch.tensor([[0.0, float("nan"), 1.0], [0.0, 0.0, 0.0]]))
    _raises(enc, td, r"state.*NaN.*state_dim=3")
    td = frames((2,))
    td.set(keys.STATE, torch.zeros(2, 5))
    _raises(enc, td, r"state.*\[\*B=\[2\], state_dim=3\].*got \(2, 5\)")


def test_bad_instructions(enc):
    _raises(enc, frames((2,), text=""), r"language_instruction.*non-empty")
    _raises(enc, frames((2,), text="   "), r"language_instruction.*non-empty")
    td = frames((2,))
    td.set(keys.INSTRUCTION, NonTensorStack("ok", "", batch_size=[2]))
    _raises(enc, td, r"language_instruction.*non-empty")
    long = "x" * 41
    _raises(enc, frames((2,), text=long), r"language_instruction.*41 tokens.*at most.*=40")
    td = frames((2,))
    del td[keys.INSTRUCTION]
    _raises(enc, td, r"language_instruction.*missing")


def test_truncation_keeps_the_first_tokens():
    e = tiny(truncate_instruction=True).eval()
    with torch.no_grad():
        long = e(frames((1,), text="y" * 40 + " and more words"))[keys.Z]
        cut = e(frames((1,), text="y" * 40))[keys.Z]
    torch.testing.assert_close(long, cut, atol=ATOL, rtol=0)


def test_bad_configuration():
    with pytest.raises(ValueError, match="pattern"):
        tiny(pattern="rnn")
    with pytest.raises(ValueError, match="in_keys"):
        tiny(in_keys=[keys.image("side"), keys.STATE])
    with pytest.raises(ValueError, match="cameras"):
        tiny(cameras=("side", "side"))
    with pytest.raises(ValueError, match="window"):
        tiny(window=3)


# -- blocks ------------------------------------------------------------------------------------------
def test_local_tokens_see_only_their_window():
    torch.manual_seed(0)
    comp = TokenCompressor(dim=16, grid=4, num_global=2, window=2, cond_dim=8, num_heads=2)
    patches, cond = torch.randn(1, 16, 16), torch.randn(1, 8)
    out = comp(patches, cond)
    moved = patches.clone()
    moved[0, 0] += 1.0  # row 0, col 0: inside window 0 only
    diff = (comp(moved, cond) - out).abs().amax(dim=-1)[0]
    assert (diff[:2] > 0).all()  # global tokens see every patch
    assert diff[2] > 0 and torch.all(diff[3:] == 0)


def test_frame_encoder_rejects_padding_that_is_not_a_prefix():
    enc = FrameEncoder(16, "transformer", num_heads=2)
    pad = torch.tensor([[False, True, False]])
    with pytest.raises(ValueError, match="left padding"):
        enc(torch.randn(1, 3, 16), pad)


@pytest.mark.parametrize(
    "pattern",
    [
        ("mamba2", "bidirectional"),  # the tiny preset's
        ("mamba2",) * 3 + ("bidirectional",) + ("mamba2",) * 2,  # the paper's hybrid
        ("bidirectional",) * 3,
        ("mamba2",) * 3,
        ("mamba2", "bidirectional", "bidirectional"),
    ],
)
def test_shared_prefix_equals_the_full_sequence(pattern):
    """encode_shared (the prefix scanned once, carried into each row) gives forward's z and
    gradients on the concatenated, left-padded sequence, whatever the layer pattern."""
    torch.manual_seed(0)
    enc = FrameEncoder(
        32, pattern, num_heads=4, mixer_options={"mamba2": {"d_state": 8, "head_dim": 16}}
    )
    prefix = torch.randn(3, 6, 32, requires_grad=True)
    x = torch.randn(7, 5, 32, requires_grad=True)
    pad = torch.tensor([[True] * 2 + [False] * 4, [False] * 6, [True] * 5 + [False]])
    index = torch.tensor([0, 1, 1, 0, 2, 2, 1])
    full = torch.cat([prefix[index], x], 1)
    full_pad = torch.cat([pad[index], torch.zeros(7, 5, dtype=torch.bool)], 1)
    weights = torch.randn(7, 32)
    shared = enc.encode_shared(prefix, x, index, pad)
    grads = torch.autograd.grad((shared * weights).sum(), (prefix, x))
    reference = enc(full, full_pad)
    expected = torch.autograd.grad((reference * weights).sum(), (prefix, x))
    torch.testing.assert_close(shared, reference, atol=ATOL, rtol=0)
    for got, want in zip(grads, expected, strict=True):
        torch.testing.assert_close(got, want, atol=1e-4, rtol=0)
    with pytest.raises(ValueError, match="index"):
        enc.encode_shared(prefix, x, torch.full((7,), 3), pad)


def test_text_stride_pools_instruction_tokens():
    """Pooling bytes shortens the frame-encoder sequence; the instruction still changes z."""
    enc1 = ObservationEncoder.from_preset("tiny", cameras=("side",), state_dim=4, text_stride=1)
    enc4 = ObservationEncoder.from_preset("tiny", cameras=("side",), state_dim=4)
    assert enc4.config.text_stride == 4
    t1, _ = enc1._instruction_tokens(["pick up the red cube"])  # 20 bytes
    t4, _ = enc4._instruction_tokens(["pick up the red cube"])
    assert t1.shape[1] == 20 and t4.shape[1] == 5
    td = TensorDict(
        {
            ("observation", "image", "side"): torch.randint(
                0, 256, (2, 3, 32, 32), dtype=torch.uint8
            ),
            ("observation", "state"): torch.randn(2, 4),
        },
        [2],
    )
    a = enc4(td.clone().set("language_instruction", "pick up the red cube"))["recat", "z"]
    b = enc4(td.clone().set("language_instruction", "pick up the blue cube"))["recat", "z"]
    assert not torch.allclose(a, b)
    with pytest.raises(ValueError, match="text_stride"):
        ObservationEncoder.from_preset("tiny", text_stride=0)


def test_without_cameras_the_frame_is_instruction_and_proprioception():
    e = tiny(cameras=()).eval()
    assert e.vision is None and e.in_keys == [keys.STATE, keys.INSTRUCTION]
    td = frames((2, 3), cameras=())
    with torch.no_grad():
        z = e(td.clone())[keys.Z]
        other = td.clone()
        other[keys.STATE][0, 1] += 1.0
        moved = e(other)[keys.Z]
        text = e(frames((2, 3), cameras=(), text="push the cube"))[keys.Z]
    assert z.shape == (2, 3, e.out_dim) and torch.isfinite(z).all()
    assert not torch.allclose(moved[0, 1], z[0, 1]) and torch.equal(moved[1], z[1])
    assert not torch.allclose(text, z)  # still instruction-conditioned
