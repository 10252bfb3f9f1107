"""The optional DINOv2 backbone through timm, with weights from a local file."""
import pytest
import torch
from safetensors.torch import save_file

from physlabel.errors import UserError
from physlabel.model.physvggt import CONFIGS, PhysVGGT
from physlabel.training.checkpoint import load_backbone_weights

timm = pytest.importorskip("timm")

# The ViT-S/14 reg4 DINOv2 architecture: the same code path as ViT-L, small enough for CPU.
SMALL = CONFIGS["dinov2"].replace(timm_name="vit_small_patch14_reg4_dinov2", embed_dim=384, depth=12,
                                  pos_embed_size=98, dpt_features=32, unet_width=16)


def test_dinov2_loads_a_local_state_dict_strictly_and_runs(tmp_path):
    reference = timm.create_model(SMALL.timm_name, pretrained=False, num_classes=0, img_size=98)
    path = tmp_path / "dinov2_small.safetensors"
    save_file({k: v.contiguous() for k, v in reference.state_dict().items()}, str(path))
    model = PhysVGGT(config=SMALL)
    load_backbone_weights(model, path)
    for name, tensor in reference.state_dict().items():
        assert torch.equal(model.backbone.vit.state_dict()[name], tensor), name
    model.eval()
    with torch.no_grad():
        out = model(torch.rand(2, 3, 56, 70))
    assert out["maps"].shape == (2, 4, 56, 70) and out["log_mass"].shape == (2,)
    assert ((out["maps"] > 0) & (out["maps"] < 1)).all()


def test_dinov2_rejects_a_mismatched_file(tmp_path):
    path = tmp_path / "wrong.safetensors"
    save_file({"blocks.0.attn.qkv.weight": torch.zeros(3, 3)}, str(path))
    with pytest.raises(UserError, match="does not fit"):
        load_backbone_weights(PhysVGGT(config=SMALL), path)
