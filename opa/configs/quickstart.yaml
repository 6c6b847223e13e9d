# opa quickstart's defaults: opa/quickstart.py reads them from this file (shipped in the package), so this is the
# one copy; `opa quickstart --config FILE` with a copy of it, or key=value, changes them.
# Under 30 minutes on a 2-core CPU: 80 simulated videos of 16 frames in the hard look (56 train / 8 val / 16 test),
# a segmenter pre-trained (two rounds), then OPA, OPA-oracle, no-factor, no-factor-GT and SimVP trained with
# configs/cpu.yaml's settings, and every model evaluated with copy-last and two ceilings by the paper's protocol
# (112 px, frames 4, 6, 8, 10) on the test split and on 16 videos of the unseen look.
simulate: {videos: 80, frames: 16, size: 224, workers: 2, seed: 0, splits: "0.7,0.1,0.2", look: hard}
unseen: {videos: 16, frames: 16, size: 224, workers: 2, seed: 1000, splits: "0,0,1", look: unseen}
# The segmenter: configs/pretrain-seg-cpu.yaml's two rounds on augmented frames, 450 steps on the motion masks then 150
# on them and round 1's confident detections (about 14 minutes on a 2-core CPU without bfloat16 units), so one seed
# gives one segmenter (docs/results.md, "Two rounds in the budget of one"). max_minutes is a safety net for a slower
# machine (shared by the rounds as their steps are; said when it acts).
pretrain:
  include: pretrain-seg-cpu.yaml
  accelerator: cpu
  max_minutes: 24.0
  val_every: 100
  viz: 4
  eval_every: 2
  curve_every: 0
# OPA and the baselines: configs/cpu.yaml's training (opa/quickstart.py reads that file), on the CPU, bounded by the
# steps below: what 7, 3, 1 and 1 minutes bought a 2-core CPU without bfloat16 units, so one seed gives one set of
# models (docs/results.md, "Training bounded by steps"). The minutes are safety nets for a slower machine (said and
# recorded when they stop a training). Its pretrain section is not used: the segmenter is pre-trained above.
train: {accelerator: cpu, max_minutes: null}
opa_steps: 640
oracle_steps: 320
nofactor_steps: 500
simvp_steps: 210
opa_minutes: 12.0
oracle_minutes: 6.0
nofactor_minutes: 2.5
simvp_minutes: 2.5
baselines: opa-oracle,nofactor,nofactor-gt,simvp
# Scored, not trained: they read the true future, to say what moving object pixels could buy at best.
ceilings: gt-shift,gt-shift-inpaint,gt-shift-fill
# Every model is scored at the end of its budget (last.ckpt): best.ckpt is chosen on 8 validation clips, and a
# staged run's validations compare cached detections with the live segmenter's (docs/results.md, "A slower host,
# last.ckpt").
evaluate: {split: test, samples: 6, prefer: last}
pseudo_label_viz: 6
