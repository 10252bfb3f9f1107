"""The report's warm-start LR multiplier: 0.1x for trained backbone parameters loaded from --weights."""
import pytest

from physlabel.model.physvggt import CONFIGS, PhysVGGT
from physlabel.training.config import TrainConfig
from physlabel.training.loop import param_groups


@pytest.mark.parametrize("pretrained,mode", [(True, "full"), (True, "frozen"), (False, "full")])
def test_param_groups(pretrained, mode):
    model = PhysVGGT(config=CONFIGS["tiny"].replace(backbone_train=mode))
    cfg = TrainConfig(lr=1e-3)
    groups = param_groups(model, cfg, pretrained=pretrained)
    backbone = {id(p) for p in model.backbone.parameters()}
    trainable = [p for p in model.parameters() if p.requires_grad]
    assert sum(len(g["params"]) for g in groups) == len(trainable)
    for g in groups:
        warm = pretrained and id(g["params"][0]) in backbone
        assert all((id(p) in backbone) == warm for p in g["params"]) or not pretrained
        assert g["lr"] == pytest.approx(cfg.lr * cfg.warm_start_lr_mult if warm else cfg.lr)
    assert len(groups) == (2 if pretrained and mode == "full" else 1)
    assert TrainConfig().warm_start_lr_mult == 0.1
