"""PhysVGGT model: parameter counts at 1B dims, strict loading of VGGT-1B-shaped weights,
forward shapes and the ablation switches."""
from __future__ import annotations

import pytest
import torch

from physlabel.errors import UserError
from physlabel.model.aggregator import Aggregator
from physlabel.model.coupling import AttentionCoupling
from physlabel.model.physvggt import CONFIGS, PhysVGGT, VGGTBackbone, build_model, scaled_layers
from physlabel.training.checkpoint import extract_aggregator_state, load_backbone_weights


def official_vggt_aggregator_shapes() -> dict[str, tuple[int, ...]]:
    """Names and shapes of the `aggregator.` tensors of VGGT-1B model.pt / StreamVGGT
    checkpoints.pth, written from the published layout (not from our module)."""
    c, hid = 1024, 4096
    shapes: dict[str, tuple[int, ...]] = {
        "camera_token": (1, 2, 1, c), "register_token": (1, 2, 4, c),
        "patch_embed.cls_token": (1, 1, c), "patch_embed.pos_embed": (1, 1370, c),
        "patch_embed.register_tokens": (1, 4, c), "patch_embed.mask_token": (1, c),
        "patch_embed.patch_embed.proj.weight": (c, 3, 14, 14), "patch_embed.patch_embed.proj.bias": (c,),
        "patch_embed.norm.weight": (c,), "patch_embed.norm.bias": (c,),
    }

    def block(prefix: str, qk_norm: bool) -> None:
        for n in ("norm1", "norm2"):
            shapes[f"{prefix}.{n}.weight"] = (c,)
            shapes[f"{prefix}.{n}.bias"] = (c,)
        shapes[f"{prefix}.attn.qkv.weight"], shapes[f"{prefix}.attn.qkv.bias"] = (3 * c, c), (3 * c,)
        shapes[f"{prefix}.attn.proj.weight"], shapes[f"{prefix}.attn.proj.bias"] = (c, c), (c,)
        shapes[f"{prefix}.mlp.fc1.weight"], shapes[f"{prefix}.mlp.fc1.bias"] = (hid, c), (hid,)
        shapes[f"{prefix}.mlp.fc2.weight"], shapes[f"{prefix}.mlp.fc2.bias"] = (c, hid), (c,)
        shapes[f"{prefix}.ls1.gamma"] = shapes[f"{prefix}.ls2.gamma"] = (c,)
        if qk_norm:
            for n in ("q_norm", "k_norm"):
                shapes[f"{prefix}.attn.{n}.weight"] = shapes[f"{prefix}.attn.{n}.bias"] = (64,)

    for i in range(24):
        block(f"patch_embed.blocks.{i}", False)
        block(f"frame_blocks.{i}", True)
        block(f"global_blocks.{i}", True)
    return shapes


def test_parameter_counts_match_report_at_1b_dims():
    model = build_model("vggt-1b", device="meta")
    counts = model.parameter_counts()
    report = {"dpt": 22.8e6, "encoder": 5.1e6, "coupling": 0.9e6, "decoder": 3.0e6, "mass_head": 0.55e6,
              "heads_total": 32.4e6}
    for name, expected in report.items():
        assert abs(counts[name] - expected) <= 0.05 * expected, (name, counts[name])
    assert counts["trainable"] == counts["heads_total"]           # backbone frozen
    assert abs(counts["backbone"] - 909.1e6) < 0.5e6                # the aggregator of VGGT-1B


def test_independent_decoders_cost_about_four_times():
    shared = build_model("vggt-1b", device="meta").parameter_counts()["decoder"]
    indep = build_model(CONFIGS["vggt-1b"].replace(decoder="independent"), device="meta").parameter_counts()["decoder"]
    assert 3.8 < indep / shared < 4.1  # report: 12.1 M vs 3.0 M


def test_scaled_layers():
    assert scaled_layers(24) == (4, 11, 17, 23)
    assert scaled_layers(4) == (0, 1, 2, 3)
    assert scaled_layers(12)[-1] == 11 and len(set(scaled_layers(12))) == 4


def test_vggt_1b_state_dict_loads_strictly_and_runs():
    shapes = official_vggt_aggregator_shapes()
    assert len(shapes) == 1210
    total = sum(torch.Size(s).numel() for s in shapes.values())
    flat = torch.randn(total) * 0.02                                 # one buffer, sliced: ~3.6 GB
    sd, off = {}, 0
    for name, shape in shapes.items():
        n = torch.Size(shape).numel()
        sd["aggregator." + name] = flat[off:off + n].view(shape)
        off += n
    sd["camera_head.trunk.0.weight"] = torch.zeros(2)                # other heads of model.pt are ignored
    sub = extract_aggregator_state(sd)
    assert len(sub) == 1210
    cfg = CONFIGS["vggt-1b"]
    with torch.device("meta"):
        backbone = VGGTBackbone(config=cfg)
    backbone.aggregator.load_state_dict(sub, strict=True, assign=True)   # raises on any mismatch
    model = PhysVGGT(config=cfg, backbone=backbone).eval()
    assert not any(p.requires_grad for p in model.backbone.parameters())
    img = torch.rand(1, 3, 28, 42)                                    # 2 x 3 patches keeps it cheap
    with torch.no_grad():
        layers = model.backbone.aggregator(img[:, None], layers=[4, 23])
        out = model(img)
    assert [t.shape for t in layers] == [torch.Size([1, 1, 5 + 6, 2048])] * 2
    assert out["maps"].shape == (1, 4, 28, 42) and out["log_mass"].shape == (1,)
    assert torch.isfinite(out["maps"]).all() and torch.isfinite(out["log_mass"]).all()


def test_backbone_weights_file_loads_strict_and_rejects_mismatch(tmp_path):
    from safetensors.torch import save_file
    model = build_model("tiny")
    sd = {"aggregator." + k: torch.randn_like(v) for k, v in model.backbone.aggregator.state_dict().items()}
    sd["depth_head.x"] = torch.zeros(1)
    save_file(sd, str(tmp_path / "w.safetensors"))
    load_backbone_weights(model, tmp_path / "w.safetensors")
    assert torch.equal(model.backbone.aggregator.camera_token, sd["aggregator.camera_token"])
    torch.save({k: v for k, v in sd.items() if "frame_blocks.0." not in k}, tmp_path / "bad.pt")
    with pytest.raises(UserError, match="missing"):
        load_backbone_weights(model, tmp_path / "bad.pt")
    with pytest.raises(UserError, match="not found"):
        load_backbone_weights(model, tmp_path / "absent.pt")


def test_aggregator_multi_frame_shapes():
    agg = Aggregator(embed_dim=32, depth=2, num_heads=2, patch_embed_depth=1, patch_embed_heads=2, img_size=56)
    outs = agg(torch.rand(2, 3, 3, 28, 56))
    assert len(outs) == 2 and outs[0].shape == (2, 3, 5 + 2 * 4, 64)


def test_tiny_forward_shapes_and_range():
    model = build_model("tiny").eval()
    out = model(torch.rand(2, 3, 56, 70))
    assert out["maps"].shape == (2, 4, 56, 70) and out["log_mass"].shape == (2,)
    assert (out["maps"] > 0).all() and (out["maps"] < 1).all()


def test_coupling_is_identity_at_init():
    cpl = AttentionCoupling(channels=32, dim=16, n_props=4, layers=2, num_heads=4)
    b = torch.randn(2, 32, 3, 5)
    assert all(torch.equal(o, b) for o in cpl(b))


@pytest.mark.parametrize("changes", [
    {"coupling": "none"}, {"coupling": "attention", "coupling_layers": 1}, {"coupling": "cross-stitch"},
    {"coupling": "film"}, {"decoder": "independent"}, {"head": "pooled"}, {"backbone_train": "frozen"},
])
def test_ablation_switches_build_and_train_step(changes):
    model = build_model(CONFIGS["tiny"].replace(**changes))
    model.train()
    out = model(torch.rand(2, 3, 42, 42))
    assert out["maps"].shape == (2, 4, 42, 42)
    (out["maps"].mean() + out["log_mass"].mean()).backward()
    trainable = [n for n, p in model.named_parameters() if p.requires_grad]
    assert trainable and all(p.grad is not None for n, p in model.named_parameters() if p.requires_grad
                             and n.startswith("mass_head"))


def test_backbone_train_global_unfreezes_only_global_blocks():
    model = build_model(CONFIGS["tiny"].replace(backbone_train="global"))
    grads = {n for n, p in model.backbone.named_parameters() if p.requires_grad}
    assert grads and all(".global_blocks." in f".{n}" for n in grads)
    assert any("frame_blocks" in n for n, _ in model.backbone.named_parameters())


def test_causal_global_attention_lets_a_view_see_only_earlier_views():
    torch.manual_seed(0)
    agg = Aggregator(embed_dim=32, depth=2, num_heads=2, patch_embed_depth=1, patch_embed_heads=2, img_size=56,
                     global_attention="causal").eval()
    views = torch.rand(1, 3, 3, 28, 28)
    with torch.no_grad():
        joint = agg(views)
        for i in range(3):                     # view i as if only views 0..i existed
            alone = agg(views[:, :i + 1])[-1]
            assert torch.allclose(joint[-1][:, i], alone[:, i], atol=1e-5)
        agg.global_attention = "full"
        full = agg(views)
    # In the first global block the last view sees every view in both modes; the first view
    # sees the others only with full attention.
    assert torch.allclose(full[0][:, 2], joint[0][:, 2], atol=1e-5)
    assert not torch.allclose(full[0][:, 0], joint[0][:, 0], atol=1e-3)


def test_several_views_give_one_output_per_view():
    model = build_model("tiny").eval()
    with torch.no_grad():
        out = model(torch.rand(2, 3, 3, 28, 42))
        one = model(torch.rand(2, 3, 28, 42))
    assert out["maps"].shape == (6, 4, 28, 42) and out["log_mass"].shape == (6,)
    assert one["maps"].shape == (2, 4, 28, 42)
