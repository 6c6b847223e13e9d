"""Optical flow between consecutive frames, behind one interface.

The pseudo ground truth of the paper (section "Instance Segmentation") starts
from optical flow between consecutive frames; the authors used SPyNet, and the
method only needs "a good flow method". Three backends serve here:

* ``dis``: OpenCV's DIS flow, fast on a CPU, no weights. Its presets stop
  at half resolution (``finest scale`` 1), which at 112 px blurs objects of
  10 px into blobs; the ``fine`` preset here (medium, refined down to full
  resolution with 4 px patches and more variational iterations) follows
  small objects' outlines more closely, at about a sixth of the speed;
* ``farneback``: OpenCV's Farneback flow, a classical baseline, no weights;
* ``raft``: torchvision's RAFT (small or large), learned flow whose weights
  must already be on disk; it is never downloaded and never run with random
  weights by accident.

Every backend maps two RGB uint8 frames (H, W, 3) to the forward flow
(H, W, 2) float32 in pixels, (x, y): where each pixel of the first frame
moves in the second.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Literal

import cv2
import numpy as np

from opa.config import option

FlowFn = Callable[[np.ndarray, np.ndarray], np.ndarray]


@dataclass
class FlowConfig:
    backend: Literal["dis", "farneback", "raft"] = option("dis", "optical flow method: dis, farneback or raft")
    dis_preset: Literal["ultrafast", "fast", "medium", "fine"] = option(
        "fine", "DIS preset: OpenCV's ultrafast, fast, medium, or fine (medium refined to full resolution)")
    raft_weights: str | None = option(
        None, "RAFT weights (.pth state dict); unset: torchvision's cached file for the chosen model")
    raft_model: Literal["small", "large"] = option("small", "RAFT variant: small or large")
    raft_updates: int = option(12, "RAFT refinement iterations (torchvision's default is 12)")

    def __post_init__(self) -> None:
        if self.raft_updates < 1:
            raise ValueError(f"raft_updates must be >= 1, got {self.raft_updates}")


def _check_pair(a: np.ndarray, b: np.ndarray) -> None:
    if a.shape != b.shape or a.ndim != 3 or a.shape[2] != 3 or a.dtype != np.uint8 or b.dtype != np.uint8:
        raise ValueError(f"flow needs two RGB uint8 frames of one size, got {a.shape} {a.dtype} and {b.shape} {b.dtype}")


def _grey(rgb: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)


# The "fine" preset: OpenCV's medium preset with these settings changed (names of cv2's setters).
FINE_DIS = {"FinestScale": 0, "PatchSize": 4, "PatchStride": 2, "VariationalRefinementIterations": 10}


def dis_flow(preset: str = "fine") -> FlowFn:
    """DIS flow on grey images (the default backend); ``preset`` trades speed for detail.

    On the simulated stacks at 112 px, the fine preset about doubles the share
    of pseudo masks that match a moving object against OpenCV's medium preset
    (numbers in opa.motion.pseudo_labels' docstring), at about 100 frame pairs/s
    against 600 on 2 CPU cores (bench/pseudo_label.py).
    """
    presets = {"ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST, "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
               "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM, "fine": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM}
    dis = cv2.DISOpticalFlow_create(presets[preset])
    if preset == "fine":
        for name, value in FINE_DIS.items():
            getattr(dis, f"set{name}")(value)

    def flow(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        _check_pair(a, b)
        return dis.calc(_grey(a), _grey(b), None).astype(np.float32, copy=False)

    return flow


def farneback_flow() -> FlowFn:
    """Farneback flow, a classical baseline: 3 levels, a 9 px Gaussian window.

    OpenCV's often quoted 15 px box window smears the motion of a 10 px
    object over its surroundings; the smaller Gaussian window keeps masks
    closer to the object.
    """

    def flow(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        _check_pair(a, b)
        out = cv2.calcOpticalFlowFarneback(_grey(a), _grey(b), None, pyr_scale=0.5, levels=3, winsize=9,
                                           iterations=3, poly_n=5, poly_sigma=1.2,
                                           flags=cv2.OPTFLOW_FARNEBACK_GAUSSIAN)
        return out.astype(np.float32, copy=False)

    return flow


RAFT_MIN_SIDE = 128  # torchvision's RAFT refuses feature maps under 16 x 16, i.e. images under 128 px


def _ceil8(n: int) -> int:
    return -(-n // 8) * 8


def raft_weights_path(cfg: FlowConfig) -> Path:
    """The weights file RAFT will load: ``raft_weights``, else torchvision's cache file.

    Raises FileNotFoundError, in one line naming the expected file and how to
    provide it, when the file is not there: we never download and never fall
    back to random weights, which would give meaningless flow silently.
    """
    if cfg.raft_weights is not None:
        path = Path(cfg.raft_weights).expanduser()
        if not path.is_file():
            raise FileNotFoundError(f"RAFT weights not found: {path} (set flow.raft_weights to an existing .pth state dict)")
        return path
    import torch
    from torchvision.models.optical_flow import Raft_Large_Weights, Raft_Small_Weights

    weights = Raft_Small_Weights.C_T_V2 if cfg.raft_model == "small" else Raft_Large_Weights.C_T_SKHT_V2
    path = Path(torch.hub.get_dir()) / "checkpoints" / Path(weights.url).name
    if not path.is_file():
        raise FileNotFoundError(
            f"RAFT {cfg.raft_model} weights not found: expected {path}; download {weights.url} there "
            f"(or set TORCH_HOME), or pass flow.raft_weights=FILE.pth, or use flow.backend=dis")
    return path


def raft_flow(cfg: FlowConfig) -> FlowFn:
    """torchvision RAFT on the CPU with weights from disk (see :func:`raft_weights_path`).

    Frames under 128 px (the 112 px model resolution) are upsampled to 128 px
    and the flow is scaled back, since RAFT cannot run on smaller images.
    """
    import torch
    import torch.nn.functional as F
    from torchvision.models.optical_flow import raft_large, raft_small

    path = raft_weights_path(cfg)
    model = (raft_small if cfg.raft_model == "small" else raft_large)(weights=None)
    try:
        model.load_state_dict(torch.load(path, map_location="cpu", weights_only=True))
    except (RuntimeError, KeyError, TypeError) as err:  # another model's weights, or not a state dict
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise ValueError(f"{path}: not a state dict of torchvision raft_{cfg.raft_model} ({first})") from None
    model.eval()

    def to_tensor(rgb: np.ndarray) -> torch.Tensor:
        # [0, 255] -> [-1, 1], as torchvision's OpticalFlow transform does.
        return torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1)[None].float().div(127.5).sub(1.0)

    def flow(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        _check_pair(a, b)
        h, w = a.shape[:2]
        if min(h, w) < RAFT_MIN_SIDE:
            # RAFT's correlation pyramid needs >= 128 px (16 features at 1/8); 112 px model frames are
            # upsampled rather than padded, so the network sees image content, not a replicated border.
            s = RAFT_MIN_SIDE / min(h, w)
            hh, ww = _ceil8(round(h * s)), _ceil8(round(w * s))
            a, b = (cv2.resize(x, (ww, hh), interpolation=cv2.INTER_LINEAR) for x in (a, b))
        else:
            hh, ww = h, w
        # RAFT works on 1/8-resolution features: pad to a multiple of 8, crop the flow back.
        pad = (0, _ceil8(ww) - ww, 0, _ceil8(hh) - hh)
        x1 = F.pad(to_tensor(a), pad, mode="replicate")
        x2 = F.pad(to_tensor(b), pad, mode="replicate")
        with torch.no_grad():
            out = model(x1, x2, num_flow_updates=cfg.raft_updates)[-1]
        f = out[0, :, :hh, :ww].permute(1, 2, 0).numpy()
        if (hh, ww) != (h, w):
            f = cv2.resize(f, (w, h), interpolation=cv2.INTER_LINEAR) * np.array([w / ww, h / hh], np.float32)
        return f.astype(np.float32, copy=False)

    return flow


def flow_fn(cfg: FlowConfig | None = None) -> FlowFn:
    """The flow function of ``cfg.backend``: (frame_t, frame_t+1) RGB uint8 -> (H, W, 2) float32 pixels."""
    cfg = cfg or FlowConfig()
    if cfg.backend == "dis":
        return dis_flow(cfg.dis_preset)
    if cfg.backend == "farneback":
        return farneback_flow()
    if cfg.backend == "raft":
        return raft_flow(cfg)
    raise ValueError(f"unknown flow backend {cfg.backend!r}; expected dis, farneback or raft")
