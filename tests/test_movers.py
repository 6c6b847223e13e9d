"""model.movers: what moved between the last two context frames joins the segmenter's entities, with the
motion the flow measured, so an object the segmenter misses is still predicted."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import cv2
import numpy as np
import torch

from opa import config as config_lib
from opa.model import movers
from opa.motion.flow import flow_fn
from opa.model.entities import measured
from opa.model.opa import OPA
from opa.segmenter.model import Detections
from opa.training.train import TrainConfig

TINY = Path(__file__).resolve().parents[1] / "configs" / "tiny.yaml"
SIZE = 64
SQUARE = (20, 14, 34, 28)  # x0, y0, x1, y1 in `before`
SHIFT = (3, 2)             # how far it moves by `image`


def _pair() -> tuple[np.ndarray, np.ndarray]:
    """A still, textured background and a red square on it that moves by SHIFT px."""
    rng = np.random.default_rng(0)
    back = cv2.GaussianBlur(rng.integers(60, 200, (SIZE, SIZE, 3)).astype(np.uint8), (5, 5), 0)
    x0, y0, x1, y1 = SQUARE
    before, image = back.copy(), back.copy()
    before[y0:y1, x0:x1] = (220, 30, 30)
    image[y0 + SHIFT[1]:y1 + SHIFT[1], x0 + SHIFT[0]:x1 + SHIFT[0]] = (220, 30, 30)
    return before, image


def _moved_square() -> np.ndarray:
    x0, y0, x1, y1 = SQUARE
    m = np.zeros((SIZE, SIZE), bool)
    m[y0 + SHIFT[1]:y1 + SHIFT[1], x0 + SHIFT[0]:x1 + SHIFT[0]] = True
    return m


def _tensor(a: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(a).permute(2, 0, 1).float().div(255.0)[None]


def test_a_moving_square_is_found_in_the_later_frame_with_its_motion():
    before, image = _pair()
    found = movers.moving_regions(before, image, movers.rule(SIZE), flow_fn(movers.rule(SIZE).flow))
    assert found, "the moving square was not found"
    truth = _moved_square()
    iou = [(m & truth).sum() / (m | truth).sum() for m, _ in found]
    best = int(np.argmax(iou))
    assert iou[best] > 0.5  # the later frame's pixels (where the square is now), not the earlier's
    assert np.allclose(found[best][1], SHIFT, atol=0.75)
    assert not movers.moving_regions(image, image, movers.rule(SIZE), flow_fn(movers.rule(SIZE).flow))


def test_a_region_over_max_area_is_background_not_a_mover():
    # A fake flow moves a block of the frame by 3 px: at 60% of the frame it is background (a lighting change, a
    # pan the camera fit missed), as in the pseudo labels; at 10% it is a mover.
    cfg = dataclasses.replace(movers.rule(SIZE), camera="still")
    frame = np.full((SIZE, SIZE, 3), 128, np.uint8)

    def block_flow(side: int):
        def flow(a: np.ndarray, b: np.ndarray) -> np.ndarray:
            f = np.zeros((SIZE, SIZE, 2), np.float32)
            f[:side, :side] = 3.0
            return f
        return flow

    assert movers.moving_regions(frame, frame, cfg, block_flow(int(SIZE * 0.78))) == []
    small = movers.moving_regions(frame, frame, cfg, block_flow(int(SIZE * 0.32)))
    assert len(small) == 1 and 0.08 < small[0][0].mean() < 0.12


def _dets(boxes, scores, motion=None) -> Detections:
    n = len(boxes)
    return Detections(boxes=torch.tensor(boxes, dtype=torch.float32).reshape(-1, 4),
                      scores=torch.tensor(scores, dtype=torch.float32), masks=torch.rand(n, 28, 28),
                      features=torch.rand(n, 8, 14, 14),
                      motion=None if motion is None else torch.tensor(motion, dtype=torch.float32).reshape(-1, 2))


def test_merge_gives_detections_the_measured_motion_and_adds_only_movers_no_entity_covers():
    dets = _dets([[10, 10, 20, 20], [40, 40, 50, 50], [80, 80, 90, 90]], [0.95, 0.5, 0.95])
    found = _dets([[11, 10, 21, 20], [41, 40, 51, 50], [0, 30, 8, 38]], [1.0, 1.0, 1.0],
                  [[1, 0], [2, 0], [0, 3]])
    merged = movers.merge(dets, found, min_score=0.9)
    # the first mover is the entity at (10, 10); the second overlaps only a detection under min_score
    assert merged.boxes.tolist() == [[10, 10, 20, 20], [40, 40, 50, 50], [80, 80, 90, 90], [41, 40, 51, 50],
                                     [0, 30, 8, 38]]
    # each detection moves as the mover over it measured, the one no mover covers not at all
    assert merged.motion.tolist() == [[1, 0], [2, 0], [0, 0], [2, 0], [0, 3]]
    assert merged.by_motion.tolist() == [False, False, False, True, True]
    assert torch.equal(movers.without_movers(merged).boxes, dets.boxes)


def _model(*overrides: str) -> OPA:
    torch.manual_seed(0)
    cfg = config_lib.load(TrainConfig, TINY, ["model.dynamics.velocity=true", "model.min_score=0.99", *overrides])
    return OPA(cfg.model).eval()


def test_with_movers_an_untrained_opa_predicts_the_square_its_segmenter_misses_from_its_motion():
    before, image = map(_tensor, _pair())
    plain, with_movers = _model(), _model("model.movers=true")
    with torch.no_grad():
        # An untrained segmenter scores nothing at 0.99: without movers there is no entity at all.
        assert not plain.source.encode(image, before=before)[0].valid.any()
        state, _ = with_movers.source.encode(image, before=before)
        assert state.valid.sum() == 1
        i = int(torch.nonzero(state.valid[0])[0])
        x0, y0, x1, y1 = (np.array(SQUARE) + np.array(SHIFT * 2))
        box = state.boxes[0, i] * SIZE
        assert torch.allclose(box, torch.tensor([(x0 + x1) / 2, (y0 + y1) / 2, x1 - x0, y1 - y0]).float(), atol=1.5)
        start = measured(state)  # what rollout starts the entities with
        assert torch.allclose(start.velocity[0, i] * SIZE, torch.tensor(SHIFT).float(), atol=0.75)
        # The rollout carries it as an entity (boxes, masks, drawn by G); without movers nothing is.
        out = with_movers.rollout(image, 1, history=before[:, None])[0]
        assert out["valid"][0, i]
        assert not plain.rollout(image, 1, history=before[:, None])[0]["valid"].any()


def test_the_model_boxes_a_mask_as_the_store_does():
    from opa.data.store import mask_box as store_box
    from opa.model.boxes import mask_box

    rng = np.random.default_rng(0)
    for _ in range(50):
        mask = rng.random((40, 50)) > 0.97
        mask[rng.integers(0, 40), rng.integers(0, 50)] = True
        assert mask_box(mask) == store_box(mask)  # x1, y1 exclusive in both
