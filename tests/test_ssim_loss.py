"""L_pred's structural term (model.loss.ssim): what it adds, and that it trains G."""
from __future__ import annotations

import torch
from torchmetrics.functional.image import structural_similarity_index_measure

from opa.model.dynamics import DynamicsConfig
from opa.model.generator import GeneratorConfig
from opa.model.opa import OPA, LossConfig, ModelConfig
from opa.segmenter.model import SegmenterConfig


def _falling_block(size: int = 64, frames: int = 4):
    """A textured background with a red block falling 3 px a frame, and its true boxes and masks."""
    g = torch.Generator().manual_seed(0)
    world = torch.rand(3, size // 4, size // 4, generator=g).repeat_interleave(4, 1).repeat_interleave(4, 2)
    video, boxes, masks = [], [], torch.zeros(1, frames, 1, size, size)
    for t in range(frames):
        img = world.clone()
        y0 = 10 + 3 * t
        img[:, y0:y0 + 14, 20:34] = torch.tensor([1.0, 0.1, 0.1])[:, None, None]
        masks[0, t, 0, y0:y0 + 14, 20:34] = 1.0
        video.append(img)
        boxes.append(torch.tensor([[20.0, y0, 34.0, y0 + 14.0]]))
    gt = {"boxes": torch.stack(boxes)[None], "masks": masks, "visible": torch.ones(1, frames, 1, dtype=torch.bool),
          "valid": torch.ones(1, 1, dtype=torch.bool)}
    return torch.stack(video)[None], gt


def _model(weight: float) -> OPA:
    torch.manual_seed(0)
    cfg = ModelConfig(segmenter=SegmenterConfig(backbone="resnet18", init="none", image_size=64),
                      dynamics=DynamicsConfig(feature_channels=256), entities=1, copy_from="input",
                      generator=GeneratorConfig(appearance="warp", fill="inpaint", refine_background=False),
                      loss=LossConfig(ssim=weight))
    return OPA(cfg, oracle=True, load_init=False)


def test_ssim_term_is_one_minus_the_evaluated_ssim_and_adds_to_l_pred():
    frames, gt = _falling_block()
    with torch.no_grad():
        plain, _ = _model(0.0).losses(frames, gt=gt)
        terms, outs = _model(0.5).losses(frames, gt=gt)
    assert "L_ssim" not in plain  # off by default: the paper's L_pred
    # The same weights and rollout: the only difference is w (1 - SSIM), SSIM as evaluation scores it.
    expected = torch.stack([1 - structural_similarity_index_measure(o["I_hat"], frames[:, k + 1], data_range=1.0)
                            for k, o in enumerate(outs)]).mean()
    assert float(terms["L_ssim"]) > 0.01  # an untrained model's frames are not the truth
    assert torch.allclose(terms["L_ssim"], expected, atol=1e-5)
    assert torch.allclose(terms["L_pred"] - plain["L_pred"], 0.5 * terms["L_ssim"], atol=1e-5)


def test_ssim_term_reaches_the_refiner():
    frames, gt = _falling_block()
    model = _model(1.0)
    terms, _ = model.losses(frames, gt=gt)
    terms["L_ssim"].backward()
    grads = [p.grad.abs().sum() for p in model.generator.parameters() if p.grad is not None]
    assert grads and float(sum(grads)) > 0
