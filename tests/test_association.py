"""Association of tracked entities with next-frame detections by box centroids."""
from __future__ import annotations

import torch

from opa.model.association import associate

ENT = torch.tensor([[0.2, 0.2], [0.25, 0.2], [0.8, 0.8]])
DET = torch.tensor([[0.21, 0.2], [0.75, 0.8]])
ALL = torch.tensor([True, True, True])


def test_nearest_lets_two_entities_share_a_detection():
    assert associate(ENT, ALL, DET, "nearest").tolist() == [0, 0, 1]


def test_hungarian_is_one_to_one():
    assert associate(ENT, ALL, DET, "hungarian").tolist() in ([0, -1, 1], [-1, 0, 1])
    # Entity 0 is nearer to detection 0 (0.01 vs 0.04): it keeps it.
    assert associate(ENT, ALL, DET, "hungarian").tolist() == [0, -1, 1]


def test_gate_leaves_far_pairs_unmatched():
    far = torch.tensor([[0.2, 0.2], [0.2, 0.9]])
    dets = torch.tensor([[0.21, 0.2], [0.9, 0.9]])
    assert associate(far, torch.tensor([True, True]), dets, "hungarian", gate=0.2).tolist() == [0, -1]
    assert associate(far, torch.tensor([True, True]), dets, "nearest", gate=0.2).tolist() == [0, -1]
    assert associate(far, torch.tensor([True, True]), dets, "hungarian").tolist() == [0, 1]


def test_invalid_entities_and_no_detections():
    assert associate(ENT, torch.tensor([True, False, True]), DET, "nearest").tolist() == [0, -1, 1]
    assert associate(ENT, ALL, torch.zeros(0, 2), "hungarian").tolist() == [-1, -1, -1]
