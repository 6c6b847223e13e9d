"""Prediction for users: from one image, K future frames and the objects in them.

    from opa.predict import Predictor
    p = Predictor.from_checkpoint("runs/opa/checkpoints/best.ckpt")
    result = p.predict(image, steps=3)   # image: (H, W, 3) uint8 RGB
    result.frames                        # (K, S, S, 3) uint8, S the model's resolution
    result.objects[k]                    # step k: [{"entity", "box", "score", "mask"}, ...]
    result.guarded_steps                 # steps whose frame is the input, copied by model.fallback

Boxes are ``[x0, y0, x1, y1]`` in pixels of the predicted frames; masks are COCO
RLE (pycocotools) at that size. Models that need ground truth (``opa-oracle``,
``nofactor-gt``) cannot predict from an image alone.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import cv2
import numpy as np
import torch

from opa import config as config_lib
from opa.training.checkpoint import checkpoint_of, load_run, run_dir_of
from opa.data.fit import check_mode, describe, fit_image
from opa.data.store import encode_mask
from opa.io import atomic_write_json, read_json, write_image
from opa.viz import caption, grid, overlay, to_uint8, write_gif

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".webp", ".tif", ".tiff"}


@dataclass
class Prediction:
    input: np.ndarray  # (S, S, 3) uint8, the input at model resolution
    frames: np.ndarray  # (K, S, S, 3) uint8
    objects: list[list[dict[str, Any]]] = field(default_factory=list)  # per step, per object
    fit: str = "crop"  # how the input (and any real future shown beside it) was fitted to S x S
    # model.fallback: the steps (1-based) whose frame is the input, copied by the guard; objects stay D's.
    guarded_steps: list[int] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        return {"size": int(self.frames.shape[1]), "guarded_steps": list(self.guarded_steps), "steps": [
            {"step": k + 1, "objects": objs} for k, objs in enumerate(self.objects)]}


class Predictor:
    """A trained model (``opa train``, or a file of ``opa export``) that predicts from single RGB images."""

    def __init__(self, model: Any, image_size: int, fit: str = "crop", context: int = 1):
        if getattr(model, "needs_gt", False):
            raise ValueError(f"{model.method} needs ground-truth boxes of the input; it cannot predict from an image")
        check_mode(fit)
        self.model = model.eval()
        self.size = image_size
        self.fit = fit
        # Frames the model was trained to see up to the input (clips.context): the earlier ones give OPA's
        # entities their observed motion and, with model.camera, the camera's.
        self.context = context

    @classmethod
    def from_checkpoint(cls, path: str | Path, fit: str | None = None) -> "Predictor":
        """``fit`` unset: as the model's training data was imported (its ``import.yaml``), else crop."""
        ckpt = checkpoint_of(path)
        model, cfg = load_run(ckpt)
        return cls(model, model.image_size, fit or trained_fit(ckpt) or "crop", cfg.clips.context)

    def prepare(self, image: np.ndarray, log: Callable[[str], None] | None = None) -> np.ndarray:
        """RGB uint8 (H, W, 3) at the model's resolution (fitted by ``self.fit``, with a message)."""
        image = np.asarray(image)
        if image.ndim == 2:
            image = np.repeat(image[..., None], 3, -1)
        if image.ndim != 3 or image.shape[2] not in (3, 4):
            raise ValueError(f"expected an (H, W, 3) RGB image, got shape {image.shape}")
        image = image[..., :3]
        if image.dtype == np.uint16:
            image = (image.astype(np.float32) / 257.0).round().astype(np.uint8)
        elif np.issubdtype(image.dtype, np.floating):
            if image.min() < 0 or image.max() > 1:
                raise ValueError(f"a float image must hold values in [0, 1], got [{image.min():.3g}, {image.max():.3g}]")
            image = (image * 255).round().astype(np.uint8)
        elif image.dtype != np.uint8:
            raise ValueError(f"expected a uint8, uint16 or float image, got {image.dtype}")
        if image.shape[:2] != (self.size, self.size):
            if log is not None:
                log(f"input: {describe(image.shape[:2], (self.size, self.size), self.fit)}, the model's size")
            image = fit_image(image, (self.size, self.size), self.fit)
        return np.ascontiguousarray(image)

    @torch.no_grad()
    def predict(self, image: np.ndarray, steps: int = 3, log: Callable[[str], None] | None = None,
                history: list[np.ndarray] | None = None) -> Prediction:
        """``steps`` frames predicted from ``image``, and per step the objects' boxes, scores and masks.

        ``history``: the frames before ``image``, oldest first, as far apart as the predicted steps; a
        model trained with context frames (``self.context``) reads the last ``context - 1`` of them."""
        if steps < 1:
            raise ValueError(f"steps must be at least 1, got {steps}")

        def tensor(rgb: np.ndarray) -> torch.Tensor:
            return torch.from_numpy(rgb).permute(2, 0, 1).float().div(255)[None]
        rgb = self.prepare(image, log)
        x = tensor(rgb)
        want = self.context - 1
        past = list(history or [])[-want:] if want else []
        if want and len(past) < want and log is not None:
            log(f"the model was trained with {self.context} context frames and is given {len(past) + 1}: "
                "its objects start at rest (and a moving camera is taken as still)")
        if len(past) == want and want and getattr(self.model, "takes_history", False):
            outs = self.model.rollout(x, steps, history=torch.stack([tensor(self.prepare(f))[0] for f in past])[None])
        else:
            outs = self.model.rollout(x, steps)
        frames = np.stack([to_uint8(o["I_hat"][0]) for o in outs])
        guarded = [k for k, o in enumerate(outs, 1) if o.get("fallback")]
        if guarded and log is not None:
            log(f"step(s) {', '.join(map(str, guarded))}: the input frame, copied by model.fallback (at its last "
                "validation the model did not beat copy-last there, or had one clip); the objects are still D's")
        objects: list[list[dict[str, Any]]] = []
        for o in outs:
            step: list[dict[str, Any]] = []
            if "boxes" in o:
                # M_dyn: G's paste of each entity's mask at its predicted box, the mask in the image.
                xyxy, masks = o["boxes_xyxy"][0], o["M_dyn"][0, :, 0] > 0.5
                for e in range(xyxy.shape[0]):
                    if not bool(o["valid"][0, e]):
                        continue
                    item = {"entity": e, "box": [round(float(v), 2) for v in xyxy[e]],
                            "score": round(float(o["scores"][0, e]), 4), "mask": encode_mask(masks[e].cpu().numpy())}
                    if o.get("held") is not None:  # model.hold_below: drawn where it was found
                        item["held"] = bool(o["held"][0, e])
                    step.append(item)
            objects.append(step)
        return Prediction(rgb, frames, objects, self.fit, guarded)



def read_history(path: str | Path, frame: int, count: int, stride: int = 1) -> list[np.ndarray]:
    """The ``count`` frames of a video (or frame folder) ``path`` before ``frame``, ``stride`` apart, oldest
    first: what a model trained with ``count + 1`` context frames reads besides its input."""
    first = frame - count * stride
    if count and first < 0:
        raise ValueError(f"{path}: a model trained with {count + 1} context frames needs {count} frame(s) "
                         f"{stride} apart before --frame {frame}; start at --frame {count * stride} or later")
    if not count:
        return []
    head, rest = read_input(path, first, count - 1, stride)  # one pass over a video, not one per frame
    return [head, *rest]


def read_input(path: str | Path, frame: int = 0, future: int = 0, stride: int = 1
               ) -> tuple[np.ndarray, list[np.ndarray]]:
    """The input image of ``path`` (an image, a video file or a dataset video folder) and, for
    videos, the ``future`` real frames after it, ``stride`` apart."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file")
    if path.is_dir():
        frames_dir = path / "frames" if (path / "frames").is_dir() else path
        files = sorted(p for p in frames_dir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not files:
            raise ValueError(f"{path}: a folder without frame images")
        frames = [_read_image(p) for p in files[frame: frame + future * stride + 1: stride]]
    elif path.suffix.lower() in IMAGE_SUFFIXES:
        return _read_image(path), []
    else:
        frames = _read_video(path, frame, future, stride)
    if not frames:
        raise ValueError(f"{path}: has no frame {frame}")
    return frames[0], frames[1:]


def _read_image(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"{path}: not an image OpenCV can read")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def _read_video(path: Path, frame: int, future: int, stride: int) -> list[np.ndarray]:
    import av

    want = {frame + k * stride for k in range(future + 1)}
    got: dict[int, np.ndarray] = {}
    try:
        with av.open(str(path)) as container:
            for i, f in enumerate(container.decode(video=0)):
                if i in want:
                    got[i] = f.to_ndarray(format="rgb24")
                if i >= max(want):
                    break
    except (av.error.FFmpegError, UnicodeDecodeError, ValueError) as err:
        raise ValueError(f"{path}: not an image or a video that can be read ({err})") from None
    if frame not in got:
        raise ValueError(f"{path}: the video has no frame {frame}")
    return [got[i] for i in sorted(got)]


def trained_fit(checkpoint: Path) -> str | None:
    """The ``fit`` the run's training data was imported with (run.json -> DATA/import.yaml), if it says."""
    from opa.data.importers import ImportConfig

    try:
        settings = Path(read_json(run_dir_of(checkpoint) / "run.json")["data"]) / "import.yaml"
    except (OSError, KeyError, TypeError, ValueError):
        return None
    # A settings file that does not parse is an error naming it, not a silent crop.
    return config_lib.load(ImportConfig, settings).fit if settings.is_file() else None


def write_prediction(out: str | Path, pred: Prediction, truth: list[np.ndarray] | None = None) -> list[Path]:
    """PNG per predicted frame, ``prediction.gif`` (input, then predictions; beside the real future
    when given), ``objects.png`` (boxes and masks drawn) and ``objects.json``."""
    from opa.data.store import decode_mask

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written = [write_image(out / "input.png", pred.input)]
    for k, f in enumerate(pred.frames):
        written.append(write_image(out / f"pred_{k + 1:02d}.png", f))
    seq = [pred.input, *pred.frames]
    if truth:
        size = pred.input.shape[0]
        real = [pred.input] + [fit_image(t, (size, size), pred.fit) for t in truth]
        real += [real[-1]] * (len(seq) - len(real))
        seq = [grid([[caption(r, "real"), caption(p, "predicted")]]) for r, p in zip(real, seq)]
    written.append(write_gif(out / "prediction.gif", seq, fps=2))
    drawn = [overlay(f, [decode_mask(o["mask"]) for o in objs], [o["box"] for o in objs], scale=2)
             for f, objs in zip(pred.frames, pred.objects)]
    if drawn:
        written.append(write_image(out / "objects.png", grid([drawn])))
    written.append(atomic_write_json(out / "objects.json", pred.to_json()))
    return written
