"""Reading the model files opa writes, and ``opa export``: one place, below training and evaluation.

Three kinds of file hold weights: the checkpoints of ``opa train`` (``checkpoints/{best,last}.ckpt``:
the model, its config and the optimiser state), the segmenter of ``opa pretrain-seg``
(``segmenter.pt``), and an exported model (``opa export``: the model's weights and config, nothing
else, optionally in float16). :func:`load_checkpoint` turns a training checkpoint or an export into
the model in eval mode; :func:`load_segmenter_weights` loads a segmenter into an OPA model. Any other
file (an image, a damaged file, the wrong kind of checkpoint) is one error naming the file and what
it holds. Files are read with ``torch.load(weights_only=True)``: a shared model file cannot run code.

Evaluation and prediction read models through this module and never import the training loop.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch

from opa import config as config_lib
from opa.io import atomic_torch_save, first_sentence, read_torch_file
from opa.training.config import TrainConfig, build_model
from opa.segmenter.model import SegmenterConfig, build_segmenter

EXPORT_FORMAT = "opa-model"
EXPORT_NAME = "model.pt"

KINDS = {
    "train": "an opa train checkpoint",
    "pretrain-seg": "an opa pretrain-seg checkpoint (the segmenter's training state)",
    "segmenter": "a segmenter (opa pretrain-seg's segmenter.pt)",
    "export": "an exported opa model (opa export)",
    "lightning": "a Lightning checkpoint that opa did not write",
    "weights": "bare weights without a config",
    "other": "a torch file that opa did not write",
}
TRAINED = "a trained model (an opa train checkpoint or an opa export file)"

# What the first bytes of files that are not torch files say they are.
def checkpoint_of(path: str | Path, prefer: str = "best") -> Path:
    """The model file a path names: the file itself, or a run folder's best (else last) checkpoint
    (``prefer="last"``: its last, else best), else the folder's exported ``model.pt``."""
    path = Path(path)
    if path.is_dir():
        order = ("best", "last") if prefer == "best" else ("last", "best")
        for rel in (*(f"checkpoints/{name}.ckpt" for name in order), EXPORT_NAME):
            if (path / rel).is_file():
                return path / rel
        raise FileNotFoundError(f"{path}: a folder without checkpoints/best.ckpt or last.ckpt (made by opa train) "
                                f"or {EXPORT_NAME} (made by opa export)")
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such checkpoint or run folder")
    return path


def run_dir_of(checkpoint: Path) -> Path:
    """The run folder of a checkpoint (``RUN/checkpoints/x.ckpt``), else the file's folder."""
    return checkpoint.parent.parent if checkpoint.parent.name == "checkpoints" else checkpoint.parent


def kind_of(blob: Any) -> str:
    """Which of :data:`KINDS` a loaded file is."""
    if not isinstance(blob, dict):
        return "other"
    if blob.get("format") == EXPORT_FORMAT:
        return "export"
    weights = blob.get("state_dict")
    if isinstance(weights, dict) and weights:
        keys = list(weights)
        if "hyper_parameters" in blob:
            config = blob["hyper_parameters"].get("config") if isinstance(blob["hyper_parameters"], dict) else None
            if isinstance(config, dict) and all(k.startswith("model.") for k in keys):
                return "train"
            if isinstance(config, dict) and all(k.startswith("segmenter.") for k in keys):
                return "pretrain-seg"
            return "lightning"
        if isinstance(blob.get("config"), dict) and "backbone" in blob["config"]:
            return "segmenter"
    if blob and all(isinstance(v, torch.Tensor) for v in blob.values()):
        return "weights"
    return "other"


def load_checkpoint(path: str | Path, map_location: str = "cpu") -> Any:
    """The model of a training checkpoint (``best.ckpt``, ``last.ckpt``) or an exported file, in eval mode.

    ``model.method`` says which (opa, opa-oracle, nofactor, nofactor-gt).
    """
    return _load(Path(path), map_location)[0]


def load_run(path: str | Path, map_location: str = "cpu") -> tuple[Any, TrainConfig]:
    """:func:`load_checkpoint`'s model and the training config it was saved with (its clips' context, ...)."""
    model, cfg, _ = _load(Path(path), map_location)
    return model, cfg


def _load(path: Path, map_location: str = "cpu") -> tuple[Any, TrainConfig, dict[str, Any]]:
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such checkpoint")
    blob = read_torch_file(path, "a checkpoint", map_location)
    kind = kind_of(blob)
    if kind == "train":
        saved, weights = blob["hyper_parameters"]["config"], {k[len("model."):]: v for k, v in blob["state_dict"].items()}
    elif kind == "export":
        saved, weights = blob["config"], blob["state_dict"]
    else:
        raise ValueError(f"{path}: {KINDS[kind]}, not {TRAINED}{_segmenter_hint(path, kind)}")
    try:
        cfg = config_lib.load(TrainConfig, None, saved)
    except ValueError as err:
        raise ValueError(f"{path}: its saved config does not load in this version of opa ({err})") from None
    model = build_model(cfg, load_init=False)
    try:
        model.load_state_dict(weights)  # float16 exports are copied into the float32 model
    except RuntimeError as err:
        raise ValueError(f"{path}: its weights do not fit the model its config describes "
                         f"({first_sentence(err)})") from None
    return model.eval(), cfg, blob


def _segmenter_hint(path: Path, kind: str) -> str:
    if kind == "segmenter":
        return f"; it holds the segmenter alone: `opa train DATA --segmenter {path}` trains a model on it"
    if kind == "pretrain-seg":
        seg = run_dir_of(path) / "segmenter.pt"
        if seg.is_file():
            return f"; it holds the segmenter alone: `opa train DATA --segmenter {seg}` trains a model on it"
        return f"; it holds the segmenter alone, and its pre-training has not finished (no {seg} yet)"
    return ""


def load_segmenter_weights(model: Any, path: str | Path) -> Path:
    """Segmenter weights written by ``opa pretrain-seg`` into ``model`` (an OPA); returns the file read.

    ``path`` is a ``segmenter.pt`` or the pre-training folder holding one.
    """
    path, blob = _segmenter_file(path)
    saved = blob["config"]
    ours = config_lib.to_dict(model.cfg.segmenter)
    # The settings that give the weights their shapes (and the frame size they were trained at); a file
    # older than a setting was made with its default.
    saved = {**config_lib.to_dict(type(model.cfg.segmenter)()), **saved}
    for key in ("backbone", "norm", "image_size", "box_head_width", "mask_head_width"):
        if saved[key] != ours[key]:
            raise ValueError(f"{path}: segmenter {key} is {saved[key]!r} but the model config says {ours[key]!r} "
                             f"(set model.segmenter.{key}={saved[key]})")
    try:
        model.segmenter.load_state_dict(blob["state_dict"])
    except RuntimeError as err:
        raise ValueError(f"{path}: its weights do not fit model.segmenter "
                         f"({first_sentence(err)})") from None
    return path


def load_segmenter(path: str | Path) -> Any:
    """The Segmenter a ``segmenter.pt`` of ``opa pretrain-seg`` holds (or the pre-training folder holding one),
    built with its own saved settings, in eval mode."""
    path, blob = _segmenter_file(path)
    seg = build_segmenter(config_lib.load(SegmenterConfig, overrides=blob["config"]), load_weights=False)
    try:
        seg.load_state_dict(blob["state_dict"])
    except RuntimeError as err:
        raise ValueError(f"{path}: its weights do not fit its own settings ({first_sentence(err)})") from None
    return seg.eval()


def _segmenter_file(path: str | Path) -> tuple[Path, dict[str, Any]]:
    """The ``segmenter.pt`` at ``path`` (or in the folder ``path``) and its contents; a clear error for anything else."""
    path = Path(path)
    if path.is_dir():
        if not (path / "segmenter.pt").is_file():
            raise FileNotFoundError(f"{path}: a folder without segmenter.pt{_folder_hint(path)}")
        path = path / "segmenter.pt"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no segmenter checkpoint (made by `opa pretrain-seg DATA --out DIR`)")
    blob = read_torch_file(path, "a segmenter (opa pretrain-seg's segmenter.pt)")
    kind = kind_of(blob)
    if kind != "segmenter":
        raise ValueError(f"{path}: {KINDS[kind]}, not a segmenter; {_segmenter_instead(path, kind)}")
    return path, blob


def _folder_hint(folder: Path) -> str:
    if (folder / "pretrain-seg" / "segmenter.pt").is_file():
        return f"; an opa train run: pass {folder / 'pretrain-seg' / 'segmenter.pt'}"
    if (folder / "checkpoints" / "last.ckpt").is_file():
        return f" yet: its pre-training has not finished; run `opa pretrain-seg DATA --out {folder}` again to complete it"
    return " (made by `opa pretrain-seg DATA --out DIR`)"


def _segmenter_instead(path: Path, kind: str) -> str:
    run = run_dir_of(path)
    if kind == "train":
        found = [run / "pretrain-seg" / "segmenter.pt"]
        if (run / "run.json").is_file():
            try:
                recorded = json.loads((run / "run.json").read_text()).get("segmenter")
            except (ValueError, OSError):
                recorded = None
            if recorded:
                found.append(Path(recorded))
        seg = next((p for p in found if p.is_file()), None)
        if seg is not None:
            return f"pass {seg}"
    if kind == "pretrain-seg":
        if (run / "segmenter.pt").is_file():
            return f"pass {run / 'segmenter.pt'}"
        return (f"its pre-training has not finished: run `opa pretrain-seg DATA --out {run}` again, "
                f"which writes {run / 'segmenter.pt'}")
    return "pass the segmenter.pt that opa pretrain-seg writes"


def export_model(source: str | Path, out: str | Path | None = None, half: bool = False) -> dict[str, Any]:
    """Write the model of a run (folder or checkpoint) as a file that predicts: weights and config only.

    ``half`` stores floating-point weights in float16 (half the size; loaded back into float32).
    Returns the paths, the method and both files' sizes in bytes.
    """
    ckpt = checkpoint_of(source)
    model, cfg, blob = _load(ckpt)
    out = Path(out) if out is not None else run_dir_of(ckpt) / EXPORT_NAME
    if out.is_dir():
        out = out / EXPORT_NAME
    if out.resolve() == ckpt.resolve():
        raise ValueError(f"{out}: is the file being exported; choose another --out")
    dtype = torch.float16 if half else torch.float32
    weights = {k: v.to(dtype) if v.is_floating_point() else v for k, v in model.state_dict().items()}
    source_info = blob.get("source") if kind_of(blob) == "export" else {
        "checkpoint": str(ckpt.resolve()), "epoch": blob.get("epoch"), "global_step": blob.get("global_step")}
    atomic_torch_save({"format": EXPORT_FORMAT, "version": 1, "method": cfg.method, "dtype": str(dtype).split(".")[1],
                       "config": config_lib.to_dict(cfg), "state_dict": weights, "source": source_info}, out)
    return {"out": out, "checkpoint": ckpt, "method": cfg.method, "dtype": str(dtype).split(".")[1],
            "bytes": out.stat().st_size, "checkpoint_bytes": ckpt.stat().st_size}
