# opa quickstart's defaults: opa/quickstart.py reads them from this file (shipped in the package), so this is the
# one copy; `opa quickstart --config FILE` with a copy of it, or key=value, changes them.
# Under 30 minutes on a 2-core CPU: 80 simulated videos of 16 frames in the hard look (56 train / 8 val /
# 16 test), a ResNet-18-FPN segmenter from random init pre-trained 300 + 100 steps or 7.5 min (two rounds; bf16
# where the CPU has bfloat16 units), then OPA (7 min, staged),
# OPA-oracle (3 min, staged), no-factor, no-factor-GT and simvp (1 min each: OPA's 7 would not fit the 30) trained
# with the CPU settings of configs/cpu.yaml (precision auto), evaluated with copy-last and two ceilings by the paper's protocol (112 px, frames 4, 6, 8, 10) on the
# test split and on 16 videos of the unseen look (textures, lights and camera the hard look never draws).
simulate: {videos: 80, frames: 16, size: 224, workers: 2, seed: 0, splits: "0.7,0.1,0.2", look: hard}
unseen: {videos: 16, frames: 16, size: 224, workers: 2, seed: 1000, splits: "0,0,1", look: unseen}
# The segmenter: configs/pretrain-seg-cpu.yaml's, with fewer steps. With torchvision's head sizes its 300 + 100
# steps took 4.8 min with bf16 on a CPU with AMX and ~21 min in float32 on one without bfloat16 units; with the
# CPU heads (segmenter-cpu.yaml) that CPU trained 268 + 72 of them in the bound (mask AP50 0.520, 2026-12-17).
# max_minutes bounds them (both rounds), so a slower machine trains fewer steps, not for longer.
pretrain:
  include: pretrain-seg-cpu.yaml
  accelerator: cpu
  steps: 300
  max_minutes: 7.5
  warmup_steps: 30
  val_every: 100
  viz: 4
  eval_every: 2
  curve_every: 0
  self_train: {every: 4, steps: 100}
# OPA and the baselines: configs/cpu.yaml's training (opa/quickstart.py reads that file), on the CPU, with the
# wall-time budgets below in place of its max_minutes. Its pretrain section is not used: the segmenter is
# pre-trained above and handed to every model that has one.
train: {accelerator: cpu, max_minutes: null}
opa_minutes: 7.0
oracle_minutes: 3.0
nofactor_minutes: 1.0
simvp_minutes: 1.0
baselines: opa-oracle,nofactor,nofactor-gt,simvp
# Scored, not trained: they read the true future, to say what moving object pixels could buy at best.
ceilings: gt-shift,gt-shift-fill
# Every model is scored at the end of its budget (last.ckpt): best.ckpt is chosen on 8 validation clips, and in a
# staged run it compares stage 1's validations (cached detections) with the joint stage's (the live segmenter).
# On the quickstart of 2026-12-17 best.ckpt gave OPA 1.051 / 0.971 x copy-last (own / unseen), last.ckpt 0.951 / 0.895
# (docs/results.md).
evaluate: {split: test, samples: 6, prefer: last}
pseudo_label_viz: 6
