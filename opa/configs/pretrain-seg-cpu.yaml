# Segmenter pre-training for a 2-core CPU: about 22 minutes, self-training included (600 steps: mask AP50
# on 100 test frames was 0.19, 0.43, 0.63, 0.66, 0.66 at 150, 300, 450, 600, 750 steps with torchvision's head
# sizes, bf16 on a CPU with AMX; docs/results.md). The network itself: segmenter-cpu.yaml.
# No pretrained weights are on such a machine, so the Mask R-CNN starts from random init.
# bf16 autocast and one RoIAlign sample per bin make a step 2.3x faster on a CPU with AMX (1.63 -> 0.72 s)
# (bench/segmenter.py --data DATA; RoIAlign's backward was the largest part of a step). precision auto:
# bf16 only where the CPU has bfloat16 units (AMX, AVX512-BF16); without them it is slower than float32.
segmenter: {include: segmenter-cpu.yaml}
# No augmentation (augment.*: off): on the quickstart's data and budget (about 330 steps, float32) mirroring and
# colour jitter (flip 0.5, brightness / contrast / saturation 0.4, hue 0.1) took mask AP50 0.498 -> 0.403 on the
# own test split and 0.215 -> 0.221 on the unseen look (docs/results.md, eighth session).
precision: auto
steps: 600
batch_size: 4
optimizer: adam
lr: 0.0003
warmup_steps: 50
# budget: each round's cosine runs over its steps or its share of max_minutes, whichever runs out first, so a round
# the time bound stops (on a CPU without bfloat16 units the quickstart's second round stops at step 80-97 of 100,
# where a cosine over the steps is still at up to a fifth of the peak) ends at rate 0. On the quickstart's data, seeds
# 0 / 1 / 2 (docs/results.md, twenty-fourth session), against steps: mask AP50 0.614 / 0.482 / 0.537 against 0.537 /
# 0.466 / 0.474 on the own test split and 0.357 / 0.316 / 0.317 against 0.306 / 0.259 / 0.261 on the unseen look;
# OPA's 7 minutes on each 0.742 / 0.808 / 0.811 against 0.778 / 0.846 / 0.938 x copy-last own test, 0.779 / 0.876 /
# 0.839 against 0.834 / 0.742 / 0.841 unseen look (means 0.787 / 0.831 against 0.854 / 0.806). Where the steps end
# first (a CPU with AMX) it changes little: the time share counts the warm-up, so early in a round that spends most of
# its share the rate is a few percent lower.
schedule: budget
grad_clip: 10.0
skip_empty: true
val_every: 250
eval_split: test
eval_every: 4
# At most 160 test frames scored (evenly spaced): the quickstart's 80 videos give 128, and 200 videos of 32 frames
# 640, whose three scorings took about 4.5 of that run's 14.3 pre-training minutes (docs/results.md, ninth session).
eval_frames: 160
viz: 6
curve_every: 150
curve_frames: 100
# Round 2 fine-tunes on round 1's confident detections of objects motion never showed.
rounds: 2
self_train:
  score: 0.8
  overlap: 0.3
  every: 2
  steps: 250
