"""The ``opa`` command: one subcommand per stage of the method.

Every stage takes its settings from a dataclass config: defaults, then
``--config FILE.yaml``, then ``--flags``, then ``key=value`` overrides, and
saves the resolved config beside its outputs.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Callable, Sequence

from opa import config as config_lib


def _resolve(cls: type, args: argparse.Namespace):
    """Config of a stage from its file, flags and ``key=value`` overrides (in that order)."""
    overrides = config_lib.parse_overrides(args.overrides)
    overrides = {**config_lib.flag_overrides(args, cls), **overrides}
    return config_lib.load(cls, args.config, overrides)


def _add_config_args(p: argparse.ArgumentParser, cls: type, skip: Sequence[str] = ()) -> None:
    p.add_argument("--config", type=Path, default=None, help="YAML config file, or a preset's name (configs/, shipped in the package: cpu.yaml, ...)")
    p.add_argument("overrides", nargs="*", metavar="key=value", help="settings overriding the config file")
    config_lib.add_flags(p, cls, skip)


def cmd_simulate(args: argparse.Namespace) -> int:
    from opa.data.sim.simulate import SimConfig, simulate

    cfg = _resolve(SimConfig, args)
    result = simulate(cfg, args.out)
    print(
        f"{args.out}: rendered {result['rendered']} video(s) ({result['frames']} frames, "
        f"{result['fps']:.1f} frames/s), {result['skipped']} already done"
    )
    return 0


def cmd_import(args: argparse.Namespace) -> int:
    from opa.data.importers import ImportConfig, import_source
    from opa.data.store import Store

    cfg = _resolve(ImportConfig, args)
    summary = import_source(args.src, args.out, cfg)
    splits = ", ".join(f"{k} {v}" for k, v in Store(args.out).manifest["splits"].items())
    print(
        f"{args.out}: imported {len(summary['imported'])} video(s), "
        f"{len(summary['resumed'])} already done, {len(summary['skipped'])} skipped; dataset: {splits}"
    )
    return 0


def cmd_inspect(args: argparse.Namespace) -> int:
    from opa.data.inspect import format_summary, render_videos, summarize

    summary = summarize(args.data)
    print(json.dumps(summary, indent=2) if args.json else format_summary(summary))
    if args.viz:
        render_videos(args.data, args.viz, args.viz_out, log=lambda m: print(m, file=sys.stderr))
    return 0


def cmd_pseudo_label(args: argparse.Namespace) -> int:
    from opa.motion.pseudo_labels import PseudoLabelConfig, label_dataset
    from opa.motion.quality import format_quality

    if args.flow is not None:
        args.overrides = [*args.overrides, f"flow.backend={args.flow}"]
    cfg = _resolve(PseudoLabelConfig, args)
    result = label_dataset(args.data, cfg, viz=args.viz)
    quality = {k: v for k, v in result["quality"].items() if v is not None}
    if quality:
        print(format_quality(quality))
    print(f"{args.data / 'labels'}: pseudo labels of {result['pairs']} frame pair(s) in {result['seconds']:.0f} s "
          f"({result['flow_seconds']:.0f} s of optical flow)")
    return 0


def cmd_pretrain_seg(args: argparse.Namespace) -> int:
    from opa.segmenter.pretrain import PretrainSegConfig, pretrain_segmenter

    cfg = _resolve(PretrainSegConfig, args)
    report = pretrain_segmenter(args.data, args.out, cfg)
    ap = report.get("mask_AP50")
    print(f"{args.out}: segmenter.pt written" + (f"; mask AP50 (all objects) {ap:.3f}" if ap is not None else ""))
    return 0


def cmd_train(args: argparse.Namespace) -> int:
    from opa.training.train import TrainConfig, train

    if args.model_name is not None:
        args.overrides = [*args.overrides, f"method={args.model_name}"]
    cfg = _resolve(TrainConfig, args)
    result = train(args.data, args.out, cfg, segmenter=args.segmenter, resume=args.resume)
    m = result["metrics"]
    if "val/mse" in m:
        best = f", best {m['best_val/mse']:.5f} (best.ckpt)" if "best_val/mse" in m else ""
        print(f"{args.out}: last val MSE {m['val/mse']:.5f}{best}; copy-last "
              f"{m.get('val/mse_copy_last', float('nan')):.5f}")
    print(f"{args.out}: checkpoints in {Path(result['out']) / 'checkpoints'}")
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    from opa.evaluation.loop import EvalConfig
    from opa.evaluation.tables import format_table
    from opa.evaluation.run import evaluate_run

    for key in ("start", "stride", "horizon"):
        if getattr(args, f"clip_{key}") is not None:
            args.overrides = [*args.overrides, f"clips.{key}={getattr(args, f'clip_{key}')}"]
    cfg = _resolve(EvalConfig, args)
    baselines = [b for b in (args.baselines or "").split(",") if b.strip()]
    result = evaluate_run(args.data, args.checkpoint, baselines, args.out, cfg,
                          log=lambda m: print(m, file=sys.stderr))
    print(format_table(result["report"], markdown=False))
    print(f"{result['out']}: metrics.json, metrics.md, figures (index.html)")
    return 0


def cmd_predict(args: argparse.Namespace) -> int:
    from opa.predict import IMAGE_SUFFIXES, Predictor, read_history, read_input, write_prediction

    image, future = read_input(args.input, args.frame, args.steps if args.truth else 0, args.stride)
    predictor = Predictor.from_checkpoint(args.checkpoint, args.fit)
    one_image = Path(args.input).suffix.lower() in IMAGE_SUFFIXES
    # As many context frames as lie before --frame (the predictor says when it is given fewer than it learnt with).
    seen = min(predictor.context - 1, args.frame // max(args.stride, 1))
    history = None if one_image else read_history(args.input, args.frame, seen, args.stride)
    pred = predictor.predict(image, args.steps, log=lambda m: print(m, file=sys.stderr), history=history)
    written = write_prediction(args.out, pred, future or None)
    n = sum(len(o) for o in pred.objects)
    print(f"{args.out}: {len(pred.frames)} predicted frame(s), {n} object record(s); {len(written)} files")
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from opa.training.checkpoint import export_model

    r = export_model(args.run, args.out, half=args.half)
    print(f"{r['out']}: the {r['method']} model in {r['dtype']}, {r['bytes'] / 1e6:.1f} MB (from {r['checkpoint']}, "
          f"{r['checkpoint_bytes'] / 1e6:.1f} MB with the optimiser state); opa predict, opa evaluate and "
          f"Predictor.from_checkpoint read it")
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from opa.report import build_report

    print(f"{build_report(args.run, args.out)}")
    return 0


def cmd_quickstart(args: argparse.Namespace) -> int:
    from opa.evaluation.tables import format_table
    from opa.quickstart import QuickstartConfig, quickstart

    cfg = _resolve(QuickstartConfig, args)
    result = quickstart(args.out, cfg, log=lambda m: print(m, file=sys.stderr))
    print(f"test split of {Path(args.out) / 'data'} (the training look):")
    print(format_table(result["report"], markdown=False))
    print(f"\n{Path(args.out) / 'data-unseen'} (a look training never saw):")
    print(format_table(result["unseen_report"], markdown=False))
    print(f"report: {result['page']}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    from opa.data.importers import ImportConfig
    from opa.data.sim.simulate import SimConfig

    parser = argparse.ArgumentParser(
        prog="opa",
        description="Object-centric video prediction without annotation (OPA).",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("simulate", help="render ShapeStacks-style falling block stacks with MuJoCo",
                       description="Render falling block stacks (ShapeStacks-style) with ground truth kept for "
                                   "evaluation. Resumes an interrupted run; --shard I/N renders one slice.")
    p.add_argument("out", type=Path, metavar="OUT", help="dataset folder to write")
    _add_config_args(p, SimConfig)
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("import", help="import videos, frame folders or a ShapeStacks (CVP) release",
                       description="Import a video file, a folder of videos, a folder of frame images, or a "
                                   "ShapeStacks release in the CVP/OPA layout into a dataset folder.")
    p.add_argument("src", type=Path, metavar="SRC", help="video file, folder of videos or frames, or CVP release")
    p.add_argument("out", type=Path, metavar="OUT", help="dataset folder to write")
    _add_config_args(p, ImportConfig)
    p.set_defaults(func=cmd_import)

    from opa.motion.pseudo_labels import PseudoLabelConfig
    from opa.segmenter.pretrain import PretrainSegConfig
    from opa.training.train import METHODS, TrainConfig

    p = sub.add_parser("pseudo-label", help="pseudo ground-truth masks from optical flow (COCO files)",
                       description="Optical flow between consecutive frames, pixels moving more than 1% of the "
                                   "image size, connected components, convex hulls: COCO instance files in "
                                   "DATA/labels/. Scores them against ground truth where it exists. Resumable.")
    p.add_argument("data", type=Path, metavar="DATA", help="dataset folder")
    p.add_argument("--viz", type=int, default=0, metavar="N", help="write N figures like the paper's Fig. 4")
    p.add_argument("--flow", choices=["dis", "farneback", "raft"], default=None,
                   help="optical flow backend (same as flow.backend=...; default dis)")
    _add_config_args(p, PseudoLabelConfig)
    p.set_defaults(func=cmd_pseudo_label)

    p = sub.add_parser("pretrain-seg", help="train the Mask R-CNN segmenter on the pseudo labels",
                       description="Train the instance segmenter on DATA's pseudo labels (Lightning; resumes from "
                                   "OUT/checkpoints/last.ckpt), then score it with COCO AP against ground truth.")
    p.add_argument("data", type=Path, metavar="DATA", help="dataset folder with labels/pseudo_*.json")
    p.add_argument("--out", type=Path, default=Path("runs/pretrain-seg"), help="run folder (default runs/pretrain-seg)")
    _add_config_args(p, PretrainSegConfig)
    p.set_defaults(func=cmd_pretrain_seg)

    p = sub.add_parser("train", help="train OPA: segmenter, dynamics and generator jointly",
                       description="Joint training (L = L_pred + c1 L_con + c2 L_seg) with Lightning: best/last "
                                   "checkpoints, --resume, TensorBoard and CSV logs, validation each epoch.")
    p.add_argument("data", type=Path, metavar="DATA", help="dataset folder with labels/pseudo_*.json")
    p.add_argument("--out", type=Path, default=Path("runs/opa"), help="run folder (default runs/opa)")
    p.add_argument("--segmenter", type=Path, default=None,
                   help="segmenter.pt from opa pretrain-seg, or its --out folder (default: pre-train one first "
                        "into OUT/pretrain-seg)")
    p.add_argument("--resume", action="store_true", help="continue the run in OUT from its last checkpoint")
    # dest is not "model": that is the config's model section, which flag_overrides would read.
    p.add_argument("--model", dest="model_name", choices=list(METHODS), default=None,
                   help="what to train (same as method=...; default opa)")
    _add_config_args(p, TrainConfig)
    p.set_defaults(func=cmd_train)

    from opa.evaluation.loop import EvalConfig
    from opa.quickstart import QuickstartConfig

    p = sub.add_parser("evaluate", help="MSE, PSNR, SSIM, LPIPS and object errors against baselines",
                       description="Evaluate a trained model and baselines on the same clips (the paper's protocol "
                                   "by default: 112 px, input frame 4, stride 2, 3 predicted) and write one table "
                                   "(Markdown + JSON) with figures.")
    p.add_argument("data", type=Path, metavar="DATA", help="dataset folder")
    p.add_argument("--checkpoint", type=Path, required=True, help="checkpoint file, run folder (opa train --out) or file of opa export")
    p.add_argument("--baselines", default="copy-last",
                   help="comma-separated: copy-last, static (the model with D's boxes held), NAME=CHECKPOINT, a "
                        "method name found as a run folder beside the checkpoint's, or the ceilings gt-shift, gt-shift-inpaint and gt-shift-fill (they "
                        "read the true future: what moving object pixels could buy at best) (default copy-last)")
    p.add_argument("--out", type=Path, default=None, help="output folder (default RUN/eval-SPLIT)")
    for key in ("start", "stride", "horizon"):
        p.add_argument(f"--{key}", dest=f"clip_{key}", type=int, default=None, help=f"clips.{key}")
    _add_config_args(p, EvalConfig)
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("predict", help="predict K future frames and objects from an image or video",
                       description="From an image (or a video's frame) predict K frames: PNGs, a GIF and "
                                   "objects.json (per step, per object: box, score, RLE mask).")
    p.add_argument("checkpoint", type=Path, metavar="CKPT", help="checkpoint file, run folder, or file of opa export")
    p.add_argument("input", type=Path, metavar="INPUT", help="image, video file, or a dataset video folder")
    p.add_argument("--steps", type=int, default=3, help="frames to predict (default 3)")
    p.add_argument("--frame", type=int, default=0, help="for a video: the input frame (default 0); a model trained "
                                                            "with context frames also reads the ones before it")
    p.add_argument("--stride", type=int, default=1, help="for a video: frames between predicted steps (default 1)")
    p.add_argument("--truth", action=argparse.BooleanOptionalAction, default=True,
                   help="for a video: show the real future beside the prediction in the GIF")
    p.add_argument("--fit", choices=("crop", "pad", "stretch"), default=None,
                   help="how an input of another aspect ratio becomes the model's square: crop (the centre), pad "
                        "(black bars) or stretch (squashed); default: as the model's training data was imported, "
                        "else crop")
    p.add_argument("--out", type=Path, default=Path("prediction"), help="output folder (default prediction)")
    p.set_defaults(func=cmd_predict, overrides=[])

    p = sub.add_parser("export", help="write a run's model for predicting: weights and config, no optimiser state",
                       description="Write the model of a training run (its best, else last, checkpoint) as one "
                                   "file that opa predict, opa evaluate and Predictor.from_checkpoint read: the "
                                   "weights and the config, without the optimiser state.")
    p.add_argument("run", type=Path, metavar="RUN", help="run folder (opa train --out) or checkpoint file")
    p.add_argument("--out", type=Path, default=None, help="file to write (default RUN/model.pt)")
    p.add_argument("--half", action="store_true", help="store the weights in float16: half the size "
                                                        "(loaded back into float32)")
    p.set_defaults(func=cmd_export, overrides=[])

    p = sub.add_parser("report", help="one HTML page for a run: config, metrics, curves, figures",
                       description="Gather a training run's outputs (evaluation, logs, pseudo labels, segmenter) "
                                   "into one self-contained HTML page.")
    p.add_argument("run", type=Path, metavar="RUN", help="run folder (opa train --out)")
    p.add_argument("--out", type=Path, default=None, help="page to write (default RUN/report.html)")
    p.set_defaults(func=cmd_report, overrides=[])

    p = sub.add_parser("quickstart", help="simulate, pseudo-label, train OPA and baselines, evaluate, report",
                       description="The whole method end to end on a small simulated set, sized for a 2-core CPU "
                                   "(under 30 minutes). Each stage skips work already done when run again.")
    p.add_argument("--out", type=Path, default=Path("runs/quickstart"), help="output folder (default runs/quickstart)")
    _add_config_args(p, QuickstartConfig)
    p.set_defaults(func=cmd_quickstart)

    p = sub.add_parser("inspect", help="summarise a dataset folder",
                       description="Videos and frames per split, frame size, annotations, objects per video.")
    p.add_argument("data", type=Path, metavar="DATA", help="dataset folder")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.add_argument("--viz", type=int, default=0, metavar="N",
                   help="draw N videos as GIFs and contact sheets with ground-truth masks (DATA/viz/index.html)")
    p.add_argument("--viz-out", type=Path, default=None, metavar="DIR", help="where --viz writes (default DATA/viz)")
    p.set_defaults(func=cmd_inspect)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    # key=value overrides may come after flags, which argparse's positional
    # matching would reject; collect them from the leftovers.
    args, extra = parser.parse_known_args(argv)
    stray = [e for e in extra if e.startswith("-") or "=" not in e]
    if stray:
        parser.error(f"unrecognized arguments: {' '.join(stray)}")
    if extra:
        args.overrides = list(getattr(args, "overrides", [])) + extra
    func: Callable[[argparse.Namespace], int] = args.func
    try:
        return func(args)
    except (ValueError, FileNotFoundError, FloatingPointError) as err:
        # Bad input is the user's to fix: one clear line, no traceback.
        print(f"opa {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return _interrupted(args)
    except SystemExit as err:
        # Lightning answers Ctrl-C during fit with its own line and sys.exit(1): say how to go on.
        if isinstance(err.__context__, KeyboardInterrupt):
            return _interrupted(args)
        raise


def _interrupted(args: argparse.Namespace) -> int:
    if args.command == "train" and not args.resume:
        hint = (f"add --resume to the same command to continue from the last checkpoint "
                f"({args.out / 'checkpoints' / 'last.ckpt'}, written each epoch)")
    elif args.command == "train":
        hint = "run the same command again to continue from the last checkpoint"
    else:
        hint = "run the same command again to resume"
    print(f"opa {args.command}: interrupted; {hint}", file=sys.stderr)
    return 130


if __name__ == "__main__":
    sys.exit(main())
