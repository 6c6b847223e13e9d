"""``opa quickstart``: the whole method, end to end, on a fresh machine in under 30 minutes.

Stages, each skipped (or resumed) when its output is already there:

1. simulate a small ShapeStacks-style set            -> OUT/data
2. pseudo-label it from optical flow                 -> OUT/data/labels
3. pre-train the segmenter on the pseudo labels      -> OUT/runs/pretrain-seg
4. train OPA, OPA-oracle, no-factor, no-factor-GT,   -> OUT/runs/<method>
   simvp
5. evaluate them with copy-last and the ceilings     -> OUT/runs/opa/eval-test
   (gt-shift, gt-shift-inpaint, gt-shift-fill) on
   the test split
6. simulate a test set in a look training never saw  -> OUT/data-unseen
7. evaluate them there too                           -> OUT/runs/opa/eval-unseen
8. write the report                                  -> OUT/report.html

Training videos have the ``hard`` look (textures, lights and camera varied per
video), and the second test set the ``unseen`` look, whose textures, lights and
camera poses the hard look never draws: the number that says whether a model
works on videos unlike its training set.

Every training stage is bounded by steps (``pretrain.steps``, ``*_steps``), so one
seed gives the same models on a machine kind, and by a time bound as a safety net
(``*_minutes``) that says when it stops a stage early on a slower machine. The defaults are read from the presets shipped in the
package: ``configs/quickstart.yaml`` (a file to copy and edit, ``--config``), which
builds on ``configs/pretrain-seg-cpu.yaml``, and ``configs/cpu.yaml`` for the training.
"""
from __future__ import annotations

import shutil
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable

from opa import config as config_lib
from opa.config import option
from opa.data.sim.simulate import SimConfig
from opa.baselines.ceilings import CEILINGS
from opa.evaluation.loop import EvalConfig
from opa.io import atomic_write_json, read_json
from opa.runtime import machine
from opa.motion.pseudo_labels import PseudoLabelConfig
from opa.segmenter.pretrain import PretrainSegConfig
from opa.training.train import TrainConfig

# Every default below is read from the presets shipped in the package (opa/configs, linked as configs/): the
# quickstart's own values from quickstart.yaml, the segmenter's pre-training from pretrain-seg-cpu.yaml (which
# quickstart.yaml includes), OPA's training from cpu.yaml (what `opa train --config configs/cpu.yaml` reads).
# None is typed twice; tests/test_presets.py checks that they agree.
_QS = config_lib.read(config_lib.PRESETS / "quickstart.yaml")


def _section(cls: type, key: str) -> Callable[[], Any]:
    return lambda: config_lib.load(cls, None, _QS.get(key) or None)


def _train_defaults() -> TrainConfig:
    """cpu.yaml's training with quickstart.yaml's ``train`` on top. Its ``pretrain`` section stays at the
    defaults, as it always has here: the quickstart pre-trains in a stage of its own (``pretrain``) and hands
    the segmenter to every model that has one, so that section is never read."""
    cpu = config_lib.load(TrainConfig, config_lib.PRESETS / "cpu.yaml", _QS.get("train") or None)
    return replace(cpu, pretrain=PretrainSegConfig())


@dataclass
class QuickstartConfig:
    simulate: SimConfig = field(default_factory=_section(SimConfig, "simulate"))
    unseen: SimConfig = field(default_factory=_section(SimConfig, "unseen"))
    pseudo_label: PseudoLabelConfig = field(default_factory=_section(PseudoLabelConfig, "pseudo_label"))
    pretrain: PretrainSegConfig = field(default_factory=_section(PretrainSegConfig, "pretrain"))
    train: TrainConfig = field(default_factory=_train_defaults)
    evaluate: EvalConfig = field(default_factory=_section(EvalConfig, "evaluate"))
    # Steps, not minutes, are the budgets, so one seed gives one set of models and scores on a machine kind: what
    # 7, 3, 1 and 1 minutes bought a 2-core CPU without bfloat16 units (docs/results.md, "Training bounded by steps").
    # Not OPA's budget for the baselines: three at OPA's would add 18 minutes to a total of about 23, past the 30.
    opa_steps: int = option(_QS["opa_steps"], "training steps of OPA")
    oracle_steps: int = option(_QS["oracle_steps"], "training steps of opa-oracle")
    nofactor_steps: int = option(_QS["nofactor_steps"], "training steps of nofactor and of nofactor-gt each")
    simvp_steps: int = option(_QS["simvp_steps"], "training steps of simvp")
    # Safety nets for a slower machine: each stops its training there, says so and records it (run.json cut_short).
    opa_minutes: float = option(_QS["opa_minutes"], "most minutes OPA's training may take")
    oracle_minutes: float = option(_QS["oracle_minutes"], "most minutes opa-oracle's training may take")
    nofactor_minutes: float = option(_QS["nofactor_minutes"], "most minutes nofactor's (and nofactor-gt's) may take")
    simvp_minutes: float = option(_QS["simvp_minutes"], "most minutes simvp's training may take")
    baselines: str = option(_QS["baselines"], "baselines trained beside OPA (comma-separated)")
    ceilings: str = option(_QS["ceilings"], "ceilings scored beside them (they read the true future: "
                                                    "what moving object pixels could buy at best; empty: none)")
    pseudo_label_viz: int = option(_QS["pseudo_label_viz"], "Fig. 4 figures of the pseudo labels")


def _stage(log: Callable[[str], None], i: int, n: int, name: str, t0: float, bounded_left: float = 0.0) -> None:
    """One line per stage: its number, what it does, the minutes spent and, while any remain, the safety time
    bounds of the stages from this one on (pre-training and each training; the rest took ~3.5 min here)."""
    left = f"; the time bounds of the stages from here: {bounded_left:g} min" if bounded_left > 0 else ""
    log(f"[{i}/{n}] {name} (at {(time.perf_counter() - t0) / 60:.1f} min{left})")


def quickstart(out: str | Path, cfg: QuickstartConfig | None = None, log: Callable[[str], None] = print
               ) -> dict[str, Any]:
    """Run (or resume) every stage into ``out``; returns timings and the evaluation report."""
    from opa.data.sim.simulate import simulate
    from opa.evaluation.run import evaluate_run
    from opa.motion.pseudo_labels import label_dataset
    from opa.motion.quality import format_quality
    from opa.report import build_report
    from opa.segmenter.pretrain import pretrain_segmenter
    from opa.training.train import METHODS, train

    cfg = cfg or QuickstartConfig()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    config_lib.save(cfg, out / "quickstart.yaml")
    data, runs = out / "data", out / "runs"
    baselines = [b.strip() for b in cfg.baselines.split(",") if b.strip()]
    for b in baselines:
        if b not in METHODS or b == "opa":
            raise ValueError(f"quickstart baselines: {b!r} is not one of {[m for m in METHODS if m != 'opa']}")
    methods = ["opa", *baselines]
    ceilings = [c.strip() for c in cfg.ceilings.split(",") if c.strip()]
    for c in ceilings:
        if c not in CEILINGS:
            raise ValueError(f"quickstart ceilings: {c!r} is not one of {list(CEILINGS)}")
    n_stages = 7 + len(methods)
    t0 = time.perf_counter()
    timings: dict[str, float] = {}
    state_file = out / "quickstart.json"
    # One entry per invocation: a rerun that skips finished stages keeps the first run's timings.
    history = read_json(state_file).get("runs", []) if state_file.is_file() else []

    def save_state(total: float | None = None) -> None:
        entry = {"started": started, "machine": here, "seconds": timings,
                 **({"total_s": round(total, 1)} if total else {})}
        atomic_write_json(state_file, {"runs": [*history, entry]})

    def timed(name: str, fn: Callable[[], Any]) -> Any:
        start = time.perf_counter()
        result = fn()
        timings[name] = round(time.perf_counter() - start, 1)
        save_state()
        return result

    started = time.strftime("%Y-%m-%dT%H:%M:%S")
    here = machine()  # the numbers differ by machine kind (bfloat16 units or not): say which ran them

    # Each method's budget: (steps, safety-net minutes).
    budget_of = {"opa": (cfg.opa_steps, cfg.opa_minutes), "opa-oracle": (cfg.oracle_steps, cfg.oracle_minutes),
                 "nofactor": (cfg.nofactor_steps, cfg.nofactor_minutes),
                 "nofactor-gt": (cfg.nofactor_steps, cfg.nofactor_minutes),
                 "simvp": (cfg.simvp_steps, cfg.simvp_minutes)}
    train_left = [sum(budget_of[m][1] for m in methods[i:]) for i in range(len(methods))]
    bounded = (cfg.pretrain.max_minutes or 0.0) + train_left[0]

    _stage(log, 1, n_stages, f"simulate {cfg.simulate.videos} videos -> {data}", t0, bounded)
    timed("simulate", lambda: simulate(cfg.simulate, data, log=log))

    _stage(log, 2, n_stages, "pseudo-label from optical flow", t0, bounded)
    labelled = timed("pseudo_label", lambda: label_dataset(data, cfg.pseudo_label, log=lambda m: None,
                                                            viz=cfg.pseudo_label_viz))
    quality = {k: v for k, v in labelled["quality"].items() if v is not None}
    if quality:
        log(format_quality(quality))

    seg_out = runs / "pretrain-seg"
    later = cfg.pretrain.self_train.steps or cfg.pretrain.steps
    steps = " + ".join([str(cfg.pretrain.steps)] + [str(later)] * (cfg.pretrain.rounds - 1))
    budget = f", stopped at {cfg.pretrain.max_minutes:g} min if not done" if cfg.pretrain.max_minutes else ""
    _stage(log, 3, n_stages, f"pre-train the segmenter ({steps} steps{budget}) -> {seg_out}", t0, bounded)
    if (seg_out / "segmenter.pt").is_file():
        log(f"{seg_out / 'segmenter.pt'}: done already")
    else:
        timed("pretrain_seg", lambda: pretrain_segmenter(data, seg_out, cfg.pretrain, log=log))

    trained_now = False
    for i, method in enumerate(methods):
        run = runs / method
        steps, minutes = budget_of[method]
        _stage(log, 4 + i, n_stages, f"train {method} ({steps} steps, stopped at {minutes:g} min if not done) -> {run}",
               t0, train_left[i])
        info = read_json(run / "run.json") if (run / "run.json").is_file() else {}
        if info.get("finished"):
            log(f"{run}: done already")
            continue
        tcfg = replace(cfg.train, method=method, max_steps=steps, max_minutes=minutes)
        resume = (run / "checkpoints" / "last.ckpt").is_file()
        seg = seg_out / "segmenter.pt" if method in ("opa", "opa-oracle") else None
        timed(f"train_{method}", lambda: train(data, run, tcfg, segmenter=seg, resume=resume, log=log))
        trained_now = True

    wanted = ["opa", "copy-last", *baselines, *ceilings]

    def evaluate_on(name: str, where: Path, ev_out: Path, step: int) -> dict[str, Any]:
        _stage(log, step, n_stages, f"evaluate on {where.name}'s {cfg.evaluate.split} split -> {ev_out}", t0)
        if (ev_out / "metrics.json").is_file() and (ev_out / "config.yaml").is_file() and not trained_now:
            report = read_json(ev_out / "metrics.json")
            same_cfg = config_lib.to_dict(config_lib.load(EvalConfig, ev_out / "config.yaml")) == \
                config_lib.to_dict(cfg.evaluate)
            if list(report["models"]) == wanted and same_cfg:
                log(f"{ev_out / 'metrics.json'}: done already")
                return report
        result = timed(f"evaluate_{name}", lambda: evaluate_run(where, runs / "opa", wanted[1:],
                                                                ev_out, cfg.evaluate, log=log))
        return result["report"]

    ev_out = runs / "opa" / f"eval-{cfg.evaluate.split}"
    report = evaluate_on("test", data, ev_out, 4 + len(methods))
    unseen = out / "data-unseen"
    _stage(log, 5 + len(methods), n_stages, f"simulate {cfg.unseen.videos} videos of the {cfg.unseen.look} look "
           f"-> {unseen}", t0)
    timed("simulate_unseen", lambda: simulate(cfg.unseen, unseen, log=log))
    unseen_report = evaluate_on("unseen", unseen, runs / "opa" / "eval-unseen", 6 + len(methods))

    _stage(log, n_stages, n_stages, f"report -> {out / 'report.html'}", t0)
    page = timed("report", lambda: build_report(runs / "opa", out / "report.html"))
    shutil.copyfile(ev_out / "metrics.md", out / "metrics.md")
    shutil.copyfile(runs / "opa" / "eval-unseen" / "metrics.md", out / "metrics-unseen.md")
    total = time.perf_counter() - t0
    save_state(total)
    log(f"quickstart finished in {total / 60:.1f} min: {page}")
    return {"report": report, "unseen_report": unseen_report, "page": str(page), "timings_s": timings,
            "seconds": total}
