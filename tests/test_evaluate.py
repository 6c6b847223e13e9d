"""opa evaluate, the baselines, predict and report: metrics on known values, tables, files users open."""
from __future__ import annotations

import base64
import json
import math
import re
import shutil
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch

from opa import config as config_lib
from opa.cli import main
from opa.data.clips import ClipConfig, ClipDataset
from opa.evaluation import metrics as M
from opa.evaluation.loop import EvalConfig
from opa.evaluation.run import evaluate_run
from opa.predict import Predictor, read_input, write_prediction
from opa.report import build_report
from opa.training.train import TrainConfig, load_checkpoint, train

TINY = Path(__file__).resolve().parents[1] / "configs" / "tiny.yaml"
CLIPS = ClipConfig(start=1, stride=2, context=1, horizon=3, size=64)
QUIET = lambda m: None  # noqa: E731


def _cfg(*overrides: str) -> TrainConfig:
    return config_lib.load(TrainConfig, TINY, list(overrides))


def _eval_cfg(**kw) -> EvalConfig:
    return EvalConfig(clips=CLIPS, split="train", batch_size=2, samples=2, **kw)


# ---- MSE over copy-last -------------------------------------------------------------------

def test_ratio_to_copy_last_has_a_standard_error_paired_by_clip():
    base = torch.tensor([[1.0, 2.0], [3.0, 4.0], [2.0, 6.0]])
    same = M.ratio_summary(base, base)
    assert same["ratio"] == pytest.approx(1.0) and same["stderr"] == pytest.approx(0.0, abs=1e-12)
    # Half of copy-last's error on every clip: exactly 0.5, however much the clips differ from each other.
    half = M.ratio_summary(0.5 * base, base)
    assert [s["ratio"] for s in half["per_step"]] == pytest.approx([0.5, 0.5])
    assert half["stderr"] == pytest.approx(0.0, abs=1e-12)
    # By hand: step 1 m = (1, 2, 2), c = (1, 3, 2): R = 5/6, d = m - R c = (1/6, -1/2, 1/3),
    # std(d) = sqrt(((1/6)^2 + (1/2)^2 + (1/3)^2) / 2), stderr = std(d) / (sqrt(3) * 2).
    model = torch.tensor([[1.0, 2.0], [2.0, 4.0], [2.0, 6.0]])
    step1 = M.ratio_summary(model, base)["per_step"][0]
    assert step1["ratio"] == pytest.approx(5 / 6)
    assert step1["stderr"] == pytest.approx(math.sqrt((1 / 36 + 1 / 4 + 1 / 9) / 2) / (math.sqrt(3) * 2))


# ---- ceilings ----------------------------------------------------------------------------

def _moving_square(shift: int = 6):
    """A bright 6 px square on a two-tone background that moves right by ``shift`` px a frame."""
    s, steps = 32, 2
    bg = torch.zeros(3, s, s)
    bg[:, :, s // 2:] = 0.3
    frames, masks, centers = [], [], []
    for t in range(steps + 1):
        x0 = 4 + t * shift
        m = torch.zeros(s, s, dtype=torch.bool)
        m[10:16, x0:x0 + 6] = True
        frames.append(torch.where(m, torch.ones(3, s, s), bg))
        masks.append(m)
        centers.append([x0 + 3.0, 13.0])
    gt = {"masks": torch.stack(masks)[None, :, None], "centers": torch.tensor(centers)[None, :, None],
          "visible": torch.ones(1, steps + 1, 1, dtype=torch.bool), "valid": torch.ones(1, 1, dtype=torch.bool)}
    return torch.stack(frames)[None], gt


def test_gt_shift_moves_the_object_and_fill_repaints_what_it_uncovered():
    from opa.baselines.ceilings import GroundTruthShift

    frames, gt = _moving_square()
    image, future = frames[:, 0], frames[:, 1:]
    shifted = GroundTruthShift("none").rollout(image, 2, {**gt, "future": future})
    filled = GroundTruthShift("truth").rollout(image, 2, {**gt, "future": future})
    for k in range(2):
        truth = future[:, k]
        copy_err = ((image - truth).abs().amax(1) > 1e-4).sum()
        shift_err = (shifted[k]["I_hat"] - truth).abs().amax(1) > 1e-4
        # The moved square is where it truly is; only the pixels it left still show it.
        uncovered = gt["masks"][0, 0, 0] & ~gt["masks"][0, k + 1, 0]
        assert torch.equal(shift_err[0], uncovered) and shift_err.sum() < copy_err
        assert torch.allclose(filled[k]["I_hat"], truth, atol=1e-4)  # pure translation: nothing left to miss
    with pytest.raises(ValueError, match="true future"):
        GroundTruthShift("truth").rollout(image, 2, gt)


def test_gt_shift_inpaint_fills_what_the_object_uncovered_from_the_background_around_it():
    from opa.baselines.ceilings import CEILINGS, GroundTruthShift

    frames, gt = _moving_square()
    image, future = frames[:, 0], frames[:, 1:]
    inpainted = CEILINGS["gt-shift-inpaint"]().rollout(image, 2, gt)  # reads no future frame
    shifted = GroundTruthShift("none").rollout(image, 2, gt)
    for k in range(2):
        truth = future[:, k]
        uncovered = gt["masks"][0, 0, 0] & ~gt["masks"][0, k + 1, 0]
        err = (inpainted[k]["I_hat"] - truth).abs().amax(1)[0]
        # The square's pixels are the truth's; where it left, the dark background around it, in 8 bits.
        assert torch.equal(inpainted[k]["I_hat"][0][:, ~uncovered], shifted[k]["I_hat"][0][:, ~uncovered])
        assert float(err[uncovered].max()) < 0.02 < float((shifted[k]["I_hat"] - truth).abs().amax(1)[0][uncovered].min())
    with pytest.raises(ValueError, match="unknown fill"):
        GroundTruthShift("psi")


# ---- metrics on known values -------------------------------------------------------------

def test_mse_is_mean_per_pixel_on_unit_scale():
    truth = torch.zeros(1, 2, 3, 4, 4)
    pred = truth.clone()
    pred[0, 0, :, 0, 0] = 1.0  # one pixel fully wrong in step 1
    assert M.mse_per_step(pred, truth).tolist() == [[3 / (3 * 16), 0.0]]


def test_psnr_on_known_error_and_cap_on_exact_frames():
    truth = torch.zeros(1, 2, 3, 8, 8)
    pred = truth.clone()
    pred[0, 0] = 0.1  # MSE 0.01 -> 20 dB
    psnr = M.psnr_per_step(pred, truth)
    assert psnr[0, 0].item() == pytest.approx(20.0, abs=1e-4)
    assert psnr[0, 1].item() == M.PSNR_CAP  # an exact copy is capped, not infinite


def test_ssim_of_an_image_with_itself_is_one_and_lower_for_noise():
    g = torch.Generator().manual_seed(0)
    x = torch.rand(1, 1, 3, 32, 32, generator=g)
    assert M.ssim_per_step(x, x).item() == pytest.approx(1.0, abs=1e-6)
    assert M.ssim_per_step(x, torch.rand(1, 1, 3, 32, 32, generator=g)).item() < 0.5


def test_standard_error_is_std_over_sqrt_n():
    m, se = M.mean_and_stderr(torch.tensor([1.0, 2.0, 3.0, 4.0]))
    assert m == 2.5 and se == pytest.approx(np.std([1, 2, 3, 4], ddof=1) / 2)


# ---- LPIPS: real loading code, weights the test makes -----------------------------------

def test_lpips_unavailable_names_the_file_and_place(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "empty"))
    fn, msg = M.load_lpips()
    assert fn is None
    assert M.LPIPS_ALEXNET in msg and str(tmp_path / "empty" / "hub" / "checkpoints") in msg


def test_lpips_with_local_alexnet_weights(tmp_path, monkeypatch):
    from torchvision.models import alexnet

    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    path = M.lpips_weights_path()
    path.parent.mkdir(parents=True)
    torch.manual_seed(0)
    torch.save(alexnet().state_dict(), path)
    fn, msg = M.load_lpips()
    assert fn is not None and str(path) in msg
    g = torch.Generator().manual_seed(1)
    a, b = torch.rand(2, 3, 64, 64, generator=g), torch.rand(2, 3, 64, 64, generator=g)
    assert fn(a, a).abs().max().item() < 1e-6
    assert (fn(a, b) > 0).all()


# ---- baselines and the evaluation run --------------------------------------------------

@pytest.fixture(scope="module")
def runs(tiny_labels, tmp_path_factory) -> Iterator[Path]:
    """OPA and the three trained baselines, a few steps each, side by side as opa quickstart lays them out."""
    root = tmp_path_factory.mktemp("runs")
    train(tiny_labels, root / "opa", _cfg("max_steps=2"), log=QUIET)
    seg = root / "opa" / "pretrain-seg" / "segmenter.pt"
    for method in ("opa-oracle", "nofactor", "nofactor-gt"):
        train(tiny_labels, root / method, _cfg("max_steps=2", f"method={method}"),
              segmenter=seg if method == "opa-oracle" else None, log=QUIET)
    yield root
    shutil.rmtree(root, ignore_errors=True)


def test_each_baseline_trains_and_predicts_frames(runs, tiny_labels):
    ds = ClipDataset(tiny_labels, "val", ClipConfig(start=0, stride=1, context=1, horizon=2, size=64))
    from opa.data.clips import collate_clips

    batch = collate_clips([ds[0]])
    for method in ("opa-oracle", "nofactor", "nofactor-gt"):
        info = json.loads((runs / method / "run.json").read_text())
        assert info["finished"] and info["method"] == method and info["steps"] == 2
        model = load_checkpoint(runs / method / "checkpoints" / "last.ckpt")
        assert model.method == method
        outs = model.rollout(batch["frames"][:, 0], 2, batch["gt"])
        assert len(outs) == 2 and outs[1]["I_hat"].shape == (1, 3, 64, 64)
        if method in ("opa-oracle", "nofactor-gt"):
            with pytest.raises(ValueError, match="ground-truth"):
                model.rollout(batch["frames"][:, 0], 2)


def test_oracle_entities_are_the_ground_truth_objects(runs, tiny_labels):
    from opa.data.clips import collate_clips
    from opa.model.dynamics import cxcywh_to_xyxy

    model = load_checkpoint(runs / "opa-oracle" / "checkpoints" / "last.ckpt")
    ds = ClipDataset(tiny_labels, "train", CLIPS)
    batch = collate_clips([ds[0]])
    gt = batch["gt"]
    ent, order = model.encode_gt(batch["frames"][:, 0], gt)
    vis = gt["visible"][0, 0] & gt["valid"][0]
    assert int(ent.valid.sum()) == min(int(vis.sum()), model.cfg.entities)
    for e in torch.nonzero(ent.valid[0]).flatten():
        o = int(order[0, e])
        assert torch.allclose(cxcywh_to_xyxy(ent.boxes[0, e], 64), gt["boxes"][0, 0, o], atol=1e-4)


def test_evaluate_run_one_table_for_all_models(runs, tiny_labels, tmp_path):
    out = tmp_path / "eval"
    result = evaluate_run(tiny_labels, runs / "opa", ["copy-last", "opa-oracle", "nofactor", "nofactor-gt"],
                          out, _eval_cfg(), log=QUIET)
    rep = result["report"]
    assert list(rep["models"]) == ["opa", "copy-last", "opa-oracle", "nofactor", "nofactor-gt"]
    ds = ClipDataset(tiny_labels, "train", CLIPS)
    direct = np.array([[np.mean((f[0] - f[k]) ** 2) for k in (1, 2, 3)]
                       for f in (ds[i]["frames"].numpy() for i in range(len(ds)))])
    cl = rep["models"]["copy-last"]["mse"]
    assert [s["mean"] for s in cl["per_step"]] == pytest.approx(direct.mean(0).tolist(), rel=1e-5)
    assert cl["mean"] == pytest.approx(direct.mean(), rel=1e-5)
    assert cl["stderr"] == pytest.approx(direct.mean(1).std(ddof=1) / math.sqrt(len(direct)), rel=1e-4)
    for name, v in rep["models"].items():
        for metric in ("mse", "psnr", "ssim"):
            assert len(v[metric]["per_step"]) == 3 and math.isfinite(v[metric]["mean"]), (name, metric)
    # Object-centric models are scored on objects; the oracle's entities are the GT objects themselves.
    assert "objects" in rep["models"]["opa"] and "objects" not in rep["models"]["nofactor"]
    orc = rep["models"]["opa-oracle"]["objects"]
    assert orc["matched"] == min(orc["objects"], orc["matched"]) and orc["matched"] > 0
    # ... so it finds moving objects (at most its N largest per clip); the counts say how many moved and were found.
    assert 0 < orc["moving_matched"] <= orc["moving"] <= orc["objects"]
    md = (out / "metrics.md").read_text()
    assert f"({orc['moving_matched']}/{orc['moving']} of those that move)" in md
    assert "| copy-last | MSE |" in md and "| nofactor-gt | SSIM |" in md
    def no_nan(c):
        raise AssertionError(f"metrics.json holds {c}, which strict JSON parsers reject")

    saved = json.loads((out / "metrics.json").read_text(), parse_constant=no_nan)
    assert saved["models"]["opa"]["mse"]["mean"] == rep["models"]["opa"]["mse"]["mean"]
    figures = json.loads((out / "figures.json").read_text())
    assert figures and all((out / f).is_file() for _, f in figures)
    assert any(f.startswith("objects_opa") for _, f in figures)


def test_copy_last_rows_need_no_checkpoint_and_unknown_baseline_is_an_error(runs, tiny_labels, tmp_path, monkeypatch):
    with pytest.raises(ValueError, match="unknown baseline"):
        evaluate_run(tiny_labels, runs / "opa", ["cvp"], tmp_path, _eval_cfg(), log=QUIET)
    # The ceilings need no checkpoint either; on falling blocks moving the objects beats copying them.
    rep = evaluate_run(tiny_labels, runs / "nofactor", ["copy-last", "gt-shift", "gt-shift-inpaint", "gt-shift-fill"],
                       tmp_path / "c", _eval_cfg(), log=QUIET)["report"]["models"]
    assert rep["gt-shift-fill"]["mse"]["mean"] < rep["gt-shift"]["mse"]["mean"] < rep["copy-last"]["mse"]["mean"]
    assert rep["gt-shift-inpaint"]["mse"]["mean"] < rep["gt-shift"]["mse"]["mean"]
    paired = rep["gt-shift"]["mse_vs_copy_last"]
    assert paired["ratio"] == pytest.approx(rep["gt-shift"]["mse"]["mean"] / rep["copy-last"]["mse"]["mean"])
    assert paired["stderr"] > 0 and len(paired["per_step"]) == CLIPS.horizon
    assert re.search(r"\| gt-shift \| MSE / copy-last \| \d\.\d{3} ± \d\.\d{3} \|",
                     (tmp_path / "c" / "metrics.md").read_text())
    # static: the evaluated model again, its D's boxes held, scored beside it on the same objects.
    import opa.evaluation.run as run_mod

    loaded = []
    real_load = run_mod.load_run

    def spy(p):
        model, cfg = real_load(p)
        loaded.append(model)
        return model, cfg

    monkeypatch.setattr(run_mod, "load_run", spy)
    rep = evaluate_run(tiny_labels, runs / "opa", ["static"], tmp_path / "s", _eval_cfg(), log=QUIET)["report"]
    assert [m.dynamics.hold_boxes for m in loaded] == [False, True]
    opa, static = rep["models"]["opa"], rep["models"]["static"]
    assert static["objects"]["matched"] == opa["objects"]["matched"]
    with pytest.raises(ValueError, match="no dynamics D"):
        evaluate_run(tiny_labels, runs / "nofactor", ["static"], tmp_path / "n", _eval_cfg(), log=QUIET)
    with pytest.raises(FileNotFoundError, match="nope: no such checkpoint"):
        evaluate_run(tiny_labels, runs / "nofactor", ["nofactor-gt", "mine=" + str(tmp_path / "nope")],
                     tmp_path, _eval_cfg(), log=QUIET)


def test_motion_is_scored_against_holding_every_box_still(runs, tiny_labels, tmp_path):
    rep = evaluate_run(tiny_labels, runs / "opa-oracle", ["static"], tmp_path, _eval_cfg(), log=QUIET)["report"]
    moving = rep["models"]["opa-oracle"]["objects"]["motion"]
    held = rep["models"]["static"]["objects"]["motion"]
    assert moving["all"]["n"] > 0 and held["all"]["static_ms"] > 0  # the tiny stacks fall within the clips
    # The static column is that baseline, on the same objects of the same run: it scores 1 against itself.
    for a, b in zip(moving["per_step"] + [moving["all"]], held["per_step"] + [held["all"]]):
        assert a["static_ms"] == pytest.approx(b["ms"]) and a["n"] == b["n"]
        if b["static_ms"]:
            assert b["ms_ratio"] == pytest.approx(1.0)
            assert a["ms_ratio"] == pytest.approx(a["ms"] / a["static_ms"])
    # Split by whether each object has moved by that step: the two groups are all of them, and on the oracle
    # (its entities the true boxes) holding an object at rest is exactly right.
    objects = rep["models"]["opa-oracle"]["objects"]
    for k, step in enumerate(moving["per_step"]):
        falling, resting = objects["motion_moving"]["per_step"][k], objects["motion_resting"]["per_step"][k]
        assert falling["n"] + resting["n"] == step["n"]
        parts = [(g["n"], g["ms"], g["static_ms"]) for g in (falling, resting) if g["n"]]
        assert sum(n * ms for n, ms, _ in parts) / step["n"] == pytest.approx(step["ms"])
        assert sum(n * s for n, _, s in parts) / step["n"] == pytest.approx(step["static_ms"])
        if resting["n"]:
            assert resting["static_ms"] <= 0.5 ** 2 + 1e-6
        if falling["n"]:
            assert falling["static_ms"] > 0.5 ** 2
    assert objects["motion_moving"]["all"]["n"] > 0
    text = (tmp_path / "metrics.md").read_text()
    assert "against static (every box held)" in text and "of the objects at rest:" in text


def test_cli_evaluate_horizon_flag(runs, tiny_labels, tmp_path, capsys):
    rc = main(["evaluate", str(tiny_labels), "--checkpoint", str(runs / "nofactor"), "--baselines", "copy-last",
               "--split", "train", "--start", "0", "--stride", "1", "--horizon", "5",
               "--no-lpips", "--out", str(tmp_path / "ev")])
    assert rc == 0
    rep = json.loads((tmp_path / "ev" / "metrics.json").read_text())
    assert rep["protocol"]["size"] == 64  # the model's resolution, not the 112 px default
    assert rep["protocol"]["horizon"] == 5 and len(rep["models"]["nofactor"]["mse"]["per_step"]) == 5
    assert "nofactor" in capsys.readouterr().out


# ---- predict and report -----------------------------------------------------------------

def test_predictor_api_and_cli(runs, tiny_labels, tmp_path, capsys):
    from opa.data.store import decode_mask
    from opa.io import write_image

    p = Predictor.from_checkpoint(runs / "opa")
    image = (np.random.default_rng(0).random((80, 100, 3)) * 255).astype(np.uint8)
    said = []
    pred = p.predict(image, steps=3, log=said.append)
    assert pred.frames.shape == (3, 64, 64, 3) and pred.frames.dtype == np.uint8
    assert said and "cropping the centre 80x80 of 100x80, then 80x80 -> 64x64 (fit crop)" in said[0]  # the import's default
    assert len(pred.objects) == 3 and pred.objects[0]
    o = pred.objects[2][0]
    assert len(o["box"]) == 4 and 0 <= o["score"] <= 1 and decode_mask(o["mask"]).shape == (64, 64)

    img = tmp_path / "in.png"
    write_image(img, image)
    assert main(["predict", str(runs / "opa"), str(img), "--steps", "2", "--out", str(tmp_path / "pred")]) == 0
    files = {f.name for f in (tmp_path / "pred").iterdir()}
    assert {"input.png", "pred_01.png", "pred_02.png", "prediction.gif", "objects.json"} <= files
    assert len(json.loads((tmp_path / "pred" / "objects.json").read_text())["steps"]) == 2

    video = next((tiny_labels / "videos").iterdir())
    first, future = read_input(video, frame=1, future=2, stride=2)
    assert first.shape == (64, 64, 3) and len(future) == 2
    write_prediction(tmp_path / "vid", p.predict(first, 2), future)
    assert (tmp_path / "vid" / "prediction.gif").is_file()

    bad = tmp_path / "notes.txt"
    bad.write_text("not an image")
    assert main(["predict", str(runs / "opa"), str(bad), "--out", str(tmp_path / "x")]) == 2
    assert "notes.txt" in capsys.readouterr().err
    with pytest.raises(ValueError, match="cannot predict"):
        Predictor.from_checkpoint(runs / "nofactor-gt")


def test_report_page_embeds_existing_images(runs, tiny_labels, tmp_path):
    evaluate_run(tiny_labels, runs / "opa", ["copy-last", "nofactor"], runs / "opa" / "eval-train",
                 _eval_cfg(), log=QUIET)
    page = build_report(runs / "opa")
    text = page.read_text()
    for heading in ("Prediction metrics", "Fig. 3", "Fig. 6", "Fig. 4", "Fig. 5", "Configuration"):
        assert heading in text
    images = re.findall(r'src="data:image/(png|gif);base64,([A-Za-z0-9+/=]+)"', text)
    assert len(images) >= 4
    for kind, data in images:
        raw = base64.b64decode(data)
        assert raw[:4] == (b"\x89PNG" if kind == "png" else b"GIF8")
    assert "nofactor" in text and "copy-last" in text


def test_cli_train_model_flag_picks_the_baseline(tiny_labels, tmp_path):
    out = tmp_path / "nf"
    assert main(["train", str(tiny_labels), "--config", str(TINY), "--model", "nofactor", "--out", str(out),
                 "max_steps=1"]) == 0
    assert json.loads((out / "run.json").read_text())["method"] == "nofactor"
    assert load_checkpoint(out / "checkpoints" / "last.ckpt").method == "nofactor"


def test_how_far_d_moves_what_is_not_an_object_is_reported(runs, tiny_labels, tmp_path):
    # A false entity (one that matches no object) is drawn wherever D puts it: the report says how far that is.
    rep = evaluate_run(tiny_labels, runs / "opa", ["static"], tmp_path, _eval_cfg(), log=QUIET)["report"]
    opa, held = rep["models"]["opa"]["objects"], rep["models"]["static"]["objects"]
    assert opa["false_entities"] == held["false_entities"] > 0
    moves = [s["mean"] for s in opa["false_entity_move_px"]]
    assert len(moves) == CLIPS.horizon and all(m > 0 for m in moves)
    assert all(s["mean"] == 0 and s["n"] == opa["false_entities"] for s in held["false_entity_move_px"])
    assert "the false entities' centres moved" in (tmp_path / "metrics.md").read_text()
