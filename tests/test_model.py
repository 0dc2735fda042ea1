"""Encoder shapes, preprocessing, pretrained loading, InfoNCE (eq. 1) and embedding."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from annotator.method.embed import embed_frames, save_embeddings
from annotator.method.model import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    AlexNetEncoder,
    EncoderConfig,
    EncoderEnsemble,
    batch_info_nce_loss,
    build_encoder,
    info_nce_loss,
    load_pretrained,
    resize_frames,
)


def test_info_nce_matches_hand_computation():
    q = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    pos = torch.tensor([[0.6, 0.8], [0.0, 1.0]])
    neg = torch.tensor([[[0.0, 1.0], [-1.0, 0.0]], [[0.8, 0.6], [0.0, -1.0]]])
    # tau = 0.5: logits (1.2 | 0, -2) and (2 | 1.2, -2)
    by_hand_1 = -math.log(math.exp(1.2) / (math.exp(1.2) + math.exp(0.0) + math.exp(-2.0)))
    by_hand_2 = -math.log(math.exp(2.0) / (math.exp(2.0) + math.exp(1.2) + math.exp(-2.0)))
    loss = info_nce_loss(q, pos, neg, tau=0.5)
    assert abs(loss.item() - (by_hand_1 + by_hand_2) / 2) < 1e-6
    assert abs(loss.item() - 0.33889368293888256) < 1e-6


def test_info_nce_is_stable_at_small_tau_and_zero_for_a_perfect_split():
    q = torch.tensor([[1.0, 0.0]])
    loss = info_nce_loss(q, q.clone(), torch.tensor([[[-1.0, 0.0]] * 16]), tau=0.001)
    assert loss.item() == 0.0  # e^{-2000} vanishes in fp32; no overflow from e^{1000}


def test_info_nce_rejects_bad_shapes_and_tau():
    q = torch.zeros(2, 4)
    with pytest.raises(ValueError, match=r"negatives \(B, n, D\)"):
        info_nce_loss(q, q, torch.zeros(2, 4))
    with pytest.raises(ValueError, match="tau must be > 0"):
        info_nce_loss(q, q, torch.zeros(2, 3, 4), tau=0.0)


def _neg_log_softmax_first(*logits: float) -> float:
    return -math.log(math.exp(logits[0]) / sum(math.exp(x) for x in logits))


def test_batch_info_nce_matches_hand_computation():
    q = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    pos = torch.tensor([[0.6, 0.8], [0.8, 0.6]])
    # tau = 0.5, labels differ: each image's partner, then both images of the other pair.
    by_hand = [
        _neg_log_softmax_first(1.2, 0.0, 1.6),  # q0: q0.p0 | q0.q1, q0.p1
        _neg_log_softmax_first(1.2, 1.6, 1.92),  # p0: p0.q0 | p0.q1, p0.p1
        _neg_log_softmax_first(1.2, 0.0, 1.6),  # q1: q1.p1 | q1.q0, q1.p0
        _neg_log_softmax_first(1.2, 1.6, 1.92),  # p1: p1.q1 | p1.q0, p1.p0
    ]
    loss = batch_info_nce_loss(q, pos, torch.tensor([0, 1]), tau=0.5)
    assert abs(loss.item() - sum(by_hand) / 4) < 1e-6
    assert abs(loss.item() - 1.2707137571) < 1e-6


def test_batch_info_nce_leaves_same_label_images_out():
    # Pairs 0 and 1 share a label: neither is the other's negative, so moving pair 1 onto pair 0
    # changes nothing for pair 0's images, and only the other-label pair 2 counts against them.
    q = torch.tensor([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])
    pos = torch.tensor([[0.6, 0.8], [0.0, 1.0], [0.0, -1.0]])
    labels = torch.tensor([3, 3, 7])
    moved = batch_info_nce_loss(torch.stack([q[0], q[0], q[2]]), torch.stack([pos[0], pos[0], pos[2]]), labels, tau=0.5)
    loss = batch_info_nce_loss(q, pos, labels, tau=0.5)
    q0 = _neg_log_softmax_first(1.2, -2.0, 0.0)  # q0.p0 | q0.q2, q0.p2
    p0 = _neg_log_softmax_first(1.2, -1.2, -1.6)  # p0.q0 | p0.q2, p0.p2
    q1 = _neg_log_softmax_first(2.0, 0.0, -2.0)  # q1.p1 | q1.q2, q1.p2
    p1 = q1
    q2 = _neg_log_softmax_first(0.0, -2.0, -1.2, 0.0, 0.0)  # q2.p2 | q2.q0, q2.p0, q2.q1, q2.p1
    p2 = _neg_log_softmax_first(0.0, 0.0, -1.6, -2.0, -2.0)  # p2.q2 | p2.q0, p2.p0, p2.q1, p2.p1
    assert abs(loss.item() - (q0 + p0 + q1 + p1 + q2 + p2) / 6) < 1e-6
    q2m = _neg_log_softmax_first(0.0, -2.0, -1.2, -2.0, -1.2)
    p2m = _neg_log_softmax_first(0.0, 0.0, -1.6, 0.0, -1.6)
    assert abs(moved.item() - (2 * q0 + 2 * p0 + q2m + p2m) / 6) < 1e-6


def test_batch_info_nce_rejects_bad_shapes_and_tau():
    q = torch.zeros(2, 4)
    with pytest.raises(ValueError, match=r"labels \(B,\)"):
        batch_info_nce_loss(q, q, torch.zeros(3))
    with pytest.raises(ValueError, match="tau must be > 0"):
        batch_info_nce_loss(q, q, torch.zeros(2), tau=-1.0)


@pytest.mark.parametrize("size, head_hidden", [(224, 4096), (112, 512), (96, 512), (64, 0)])
def test_embeddings_are_unit_vectors_of_size_d_at_every_input_size(size, head_hidden):
    torch.manual_seed(0)
    model = build_encoder(EncoderConfig(input_size=size, head_hidden=head_hidden)).eval()
    frames = torch.randint(0, 256, (3, size, size, 3), dtype=torch.uint8)
    with torch.inference_mode():
        z = model.embed(frames)
    assert z.shape == (3, 128) and z.dtype == torch.float32
    assert torch.allclose(z.norm(dim=1), torch.ones(3), atol=1e-5)


def test_width_multiplier_scales_channels():
    model = build_encoder(EncoderConfig(input_size=64, width=0.5, head_hidden=0, embed_dim=16))
    assert [m.out_channels for m in model.features if isinstance(m, torch.nn.Conv2d)] == [32, 96, 192, 128, 128]
    assert model.head[0].in_features == 128 * 36


@pytest.mark.parametrize(
    "kwargs, message",
    [({"input_size": 48}, "input_size must be an integer >= 64"), ({"embed_dim": 0}, "embed_dim"),
     ({"width": 0}, "width must be in"), ({"head_hidden": -1}, "head_hidden"), ({"members": 0}, "members must be")],
)
def test_encoder_config_errors(kwargs, message):
    with pytest.raises(ValueError, match=message):
        EncoderConfig(**kwargs)


def test_an_ensemble_embeds_its_members_side_by_side_so_similarity_is_their_mean():
    torch.manual_seed(0)
    config = EncoderConfig(input_size=64, width=0.25, head_hidden=32, embed_dim=16, members=3)
    model = build_encoder(config).eval()
    assert isinstance(model, EncoderEnsemble) and len(model.members) == 3 and config.output_dim == 48
    frames = torch.randint(0, 256, (5, 64, 64, 3), dtype=torch.uint8)
    with torch.inference_mode():
        x = model.preprocess(frames)
        z, parts = model(x), model.member_embeddings(x)
    assert z.shape == (5, 48) and parts.shape == (3, 5, 16)
    assert torch.allclose(z.norm(dim=1), torch.ones(5), atol=1e-5)
    member_sims = torch.stack([p @ p.T for p in parts])
    assert torch.allclose(z @ z.T, member_sims.mean(0), atol=1e-6)
    # Initialised one after another: the members are different functions.
    assert (parts[0] - parts[1]).abs().max() > 0.1
    with pytest.raises(ValueError, match="AlexNetEncoder is one encoder"):
        AlexNetEncoder(config)


def test_pretrained_weights_load_into_every_member():
    state = _torchvision_alexnet_state()
    model = build_encoder(EncoderConfig(input_size=64, head_hidden=512, members=2))
    loaded = load_pretrained(model, state)
    assert len(loaded) == 20 and loaded[0].startswith("members.0.") and loaded[-1].startswith("members.1.")
    for member in model.members:
        assert torch.equal(member.features[0].weight, state["features.0.weight"])


def test_preprocess_applies_imagenet_normalisation_exactly():
    model = build_encoder(EncoderConfig(input_size=64, head_hidden=0))
    frames = torch.zeros(1, 64, 64, 3, dtype=torch.uint8)
    frames[..., 0], frames[..., 1], frames[..., 2] = 0, 128, 255
    x = model.preprocess(frames)
    assert x.shape == (1, 3, 64, 64) and x.is_contiguous(memory_format=torch.channels_last)
    expected = [(v / 255 - m) / s for v, m, s in zip((0, 128, 255), IMAGENET_MEAN, IMAGENET_STD)]
    for c in range(3):
        assert torch.allclose(x[0, c], torch.full((64, 64), expected[c]), atol=1e-6)


def test_preprocess_resizes_other_sizes_to_the_input_size():
    model = build_encoder(EncoderConfig(input_size=64, head_hidden=0))
    x = model.preprocess(torch.full((2, 100, 80, 3), 200, dtype=torch.uint8))
    assert x.shape == (2, 3, 64, 64)
    assert torch.allclose(x[:, 0], torch.tensor((200 / 255 - IMAGENET_MEAN[0]) / IMAGENET_STD[0]), atol=1e-6)


def test_resize_frames_is_an_area_mean_and_identity_at_size():
    frames = np.arange(2 * 4 * 4 * 3, dtype=np.uint8).reshape(2, 4, 4, 3) * 2
    out = resize_frames(frames, 2)
    assert out.shape == (2, 2, 2, 3)
    assert out[0, 0, 0].tolist() == [frames[0, :2, :2, c].mean() for c in range(3)]  # exact 2x2 mean
    assert out[1, 1, 1, 2] == frames[1, 2:, 2:, 2].mean()
    assert resize_frames(frames, 4) is frames


def _torchvision_alexnet_state(seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    shapes = {
        "features.0.weight": (64, 3, 11, 11), "features.0.bias": (64,),
        "features.3.weight": (192, 64, 5, 5), "features.3.bias": (192,),
        "features.6.weight": (384, 192, 3, 3), "features.6.bias": (384,),
        "features.8.weight": (256, 384, 3, 3), "features.8.bias": (256,),
        "features.10.weight": (256, 256, 3, 3), "features.10.bias": (256,),
        "classifier.1.weight": (4096, 9216), "classifier.1.bias": (4096,),
        "classifier.6.bias": (1000,),  # a layer we have no place for: ignored
    }
    return {k: torch.randn(s, generator=g) for k, s in shapes.items()}


def test_pretrained_torchvision_weights_load_from_a_local_file(tmp_path):
    state = _torchvision_alexnet_state()
    path = tmp_path / "alexnet.pth"
    torch.save(state, path)
    model = build_encoder(EncoderConfig(input_size=64, head_hidden=4096))
    loaded = load_pretrained(model, path)
    assert loaded == sorted([f"features.{i}.{p}" for i in (0, 3, 6, 8, 10) for p in ("weight", "bias")]
                            + ["head.0.bias", "head.0.weight"])
    ours = model.state_dict()
    for i in (0, 3, 6, 8, 10):
        assert torch.equal(ours[f"features.{i}.weight"], state[f"features.{i}.weight"])
    assert torch.equal(ours["head.0.weight"], state["classifier.1.weight"])


def test_pretrained_skips_fc6_for_a_lighter_head_and_rejects_other_widths():
    state = _torchvision_alexnet_state()
    model = build_encoder(EncoderConfig(input_size=64, head_hidden=512))
    head_before = model.head[0].weight.clone()
    assert "head.0.weight" not in load_pretrained(model, state)
    assert torch.equal(model.head[0].weight, head_before)
    with pytest.raises(ValueError, match="need width=1.0"):
        load_pretrained(build_encoder(EncoderConfig(input_size=64, width=0.5)), state)
    del state["features.3.bias"]
    with pytest.raises(ValueError, match="lacks 'features.3.bias'"):
        load_pretrained(model, state)
    with pytest.raises(ValueError, match="does not exist"):
        load_pretrained(model, "/nonexistent/alexnet.pth")


def _tiny_model():
    torch.manual_seed(0)
    return build_encoder(EncoderConfig(input_size=64, width=0.25, head_hidden=32, embed_dim=16)).eval()


def test_embed_frames_matches_the_model_in_any_batch_size():
    model = _tiny_model()
    frames = np.random.default_rng(0).integers(0, 256, (7, 64, 64, 3), dtype=np.uint8)
    calls = []
    z = embed_frames(model, frames, batch_size=3, device="cpu", progress=lambda d, t: calls.append((d, t)),
                     precision="fp32")
    assert z.shape == (7, 16) and z.dtype == np.float32
    assert calls == [(3, 7), (6, 7), (7, 7)]
    with torch.inference_mode():
        direct = model.embed(torch.from_numpy(frames)).numpy()
    assert np.abs(z - direct).max() < 1e-6
    assert np.abs(embed_frames(model, frames, batch_size=100, device="cpu", precision="fp32") - z).max() < 1e-6


def test_mirror_averaged_embeddings_are_the_unit_sum_of_both_views():
    model = _tiny_model()
    frames = np.random.default_rng(2).integers(0, 256, (4, 64, 64, 3), dtype=np.uint8)
    plain = embed_frames(model, frames, device="cpu", precision="fp32")
    mirrored = embed_frames(model, np.ascontiguousarray(frames[:, :, ::-1]), device="cpu", precision="fp32")
    both = embed_frames(model, frames, batch_size=3, device="cpu", precision="fp32", mirror_average=True)
    expected = (plain + mirrored) / np.linalg.norm(plain + mirrored, axis=1, keepdims=True)
    assert np.abs(both - expected).max() < 1e-5
    # A frame and its mirror image get the same embedding; a symmetric frame its plain one.
    again = embed_frames(model, np.ascontiguousarray(frames[:, :, ::-1]), device="cpu", precision="fp32", mirror_average=True)
    assert np.abs(both - again).max() < 1e-5
    symmetric = np.concatenate([frames[:, :, :32], frames[:, :, :32][:, :, ::-1]], axis=2)
    assert np.abs(embed_frames(model, symmetric, device="cpu", precision="fp32", mirror_average=True)
                  - embed_frames(model, symmetric, device="cpu", precision="fp32")).max() < 1e-5


def test_embed_frames_from_a_read_only_memmap_at_another_size(tmp_path):
    model = _tiny_model()
    frames = np.random.default_rng(1).integers(0, 256, (5, 128, 128, 3), dtype=np.uint8)
    np.save(tmp_path / "f.npy", frames)
    mm = np.load(tmp_path / "f.npy", mmap_mode="r")
    z = embed_frames(model, mm, batch_size=2, device="cpu", precision="fp32")
    expected = embed_frames(model, resize_frames(frames, 64), batch_size=5, device="cpu", precision="fp32")
    assert np.abs(z - expected).max() < 1e-6


def test_bf16_embeddings_stay_close_to_fp32():
    model = _tiny_model()
    frames = np.random.default_rng(2).integers(0, 256, (6, 64, 64, 3), dtype=np.uint8)
    fp32 = embed_frames(model, frames, device="cpu", precision="fp32")
    bf16 = embed_frames(model, frames, device="cpu", precision="bf16")
    assert (fp32 * bf16).sum(axis=1).min() > 0.99


@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # torch's own jit deprecation, inside compile
def test_compiled_embedding_matches_eager_with_a_padded_last_batch():
    model = _tiny_model()
    frames = np.random.default_rng(3).integers(0, 256, (5, 64, 64, 3), dtype=np.uint8)
    eager = embed_frames(model, frames, batch_size=4, device="cpu", precision="fp32", compile=False)
    compiled = embed_frames(model, frames, batch_size=4, device="cpu", precision="fp32", compile=True)
    assert compiled.shape == (5, 16)
    assert np.abs(compiled - eager).max() < 1e-4


def test_embed_frames_rejects_non_uint8_frames():
    with pytest.raises(ValueError, match=r"\(N, H, W, 3\) uint8"):
        embed_frames(_tiny_model(), np.zeros((2, 64, 64, 3), np.float32))


def test_save_embeddings_is_atomic_and_float32(tmp_path):
    z = np.arange(6, dtype=np.float64).reshape(3, 2)
    path = save_embeddings(tmp_path / "out" / "z.npy", z)
    back = np.load(path)
    assert back.dtype == np.float32 and back.tolist() == [[0, 1], [2, 3], [4, 5]]
    assert sorted(p.name for p in path.parent.iterdir()) == ["z.npy"]
    with pytest.raises(ValueError, match="must end in .npy"):
        save_embeddings(tmp_path / "z.bin", z)
    with pytest.raises(ValueError, match="2-D"):
        save_embeddings(tmp_path / "z.npy", np.zeros(3))


def test_he_init_zero_biases_and_fan_in_scaled_weights():
    torch.manual_seed(0)
    model = build_encoder(EncoderConfig(input_size=64, head_hidden=64))
    layers = [m for m in model.modules() if isinstance(m, (torch.nn.Conv2d, torch.nn.Linear))]
    assert len(layers) == 7
    for layer in layers:
        assert torch.count_nonzero(layer.bias) == 0
        fan_in = layer.weight[0].numel()
        assert abs(float(layer.weight.detach().std()) / math.sqrt(2.0 / fan_in) - 1) < 0.1  # >= 23k weights each
