"""Associating tracked entities with the detections of the next real frame.

The paper (section "Dynamics Prediction") matches the instance predictions of
I^t to those of I^{t+1} "based on bounding box centroid proximity in image
space", repeated along the sequence so the number of entities stays fixed.
Two rules:

- ``nearest`` (the authors'): each entity takes the detection whose centroid
  is nearest; several entities may take the same detection; no gate.
- ``hungarian``: a one-to-one assignment minimising the total centroid
  distance (scipy's ``linear_sum_assignment``), pairs farther apart than
  ``gate`` (normalised image units) left unmatched.

Targets are detached by the caller: the association only picks them.
"""
from __future__ import annotations

from typing import Literal

import torch
from scipy.optimize import linear_sum_assignment


def associate(entity_centres: torch.Tensor, entity_valid: torch.Tensor, det_centres: torch.Tensor,
              rule: Literal["nearest", "hungarian"] = "nearest", gate: float | None = None) -> torch.Tensor:
    """Index of the detection matched to each entity, or -1.

    entity_centres (N, 2), entity_valid (N,) bool, det_centres (M, 2), all in the
    same units. Returns a long tensor (N,).
    """
    n = entity_centres.shape[0]
    out = torch.full((n,), -1, dtype=torch.long, device=entity_centres.device)
    if det_centres.shape[0] == 0 or not bool(entity_valid.any()):
        return out
    dist = torch.cdist(entity_centres.detach().float(), det_centres.detach().float())  # (N, M)
    if rule == "nearest":
        best_d, best = dist.min(1)
        ok = entity_valid.clone()
        if gate is not None:
            ok &= best_d <= gate
        out[ok] = best[ok]
        return out
    if rule != "hungarian":
        raise ValueError(f"unknown association rule {rule!r}; use nearest or hungarian")
    rows = torch.nonzero(entity_valid).flatten()
    r, c = linear_sum_assignment(dist[rows].cpu().numpy())
    for i, j in zip(r, c):
        if gate is None or float(dist[rows[i], j]) <= gate:
            out[rows[i]] = int(j)
    return out
