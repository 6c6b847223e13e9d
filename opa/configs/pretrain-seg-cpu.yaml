# Segmenter pre-training for a 2-core CPU, self-training included; the network itself is segmenter-cpu.yaml's
# (random init: no pretrained weights are on such a machine).
# precision auto: bf16 only where the CPU has bfloat16 units (AMX, AVX512-BF16), where it is faster
# (bench/segmenter.py); without them bf16 is slower than float32.
segmenter: {include: segmenter-cpu.yaml}
precision: auto
steps: 450
batch_size: 4
optimizer: adam
lr: 0.0003
warmup_steps: 30
# Each round's cosine ends at 0.85 of lr, as the ceiling run's first 450 steps did: ending at 0 scored lower on the
# two seeds tried (docs/results.md, "Two rounds in the budget of one").
lr_end: 0.85
# steps: the cosine runs over each round's steps, so a seed names one segmenter on a machine kind; `budget` (the
# time share too) reads the clock, which moves the rate run to run (docs/results.md, "Pre-training bounded by steps").
schedule: steps
grad_clip: 10.0
skip_empty: true
val_every: 250
eval_split: test
eval_every: 4
# At most 160 test frames scored (evenly spaced), so scoring a large data set does not eat the time bound
# (docs/results.md, "More data at the same budget").
eval_frames: 160
viz: 6
curve_every: 150
curve_frames: 100
# Round 2 fine-tunes 150 steps on round 1's confident detections of objects motion never showed, beside the motion
# masks: they name the still objects one long round unlearns (docs/results.md, "Two rounds in the budget of one").
rounds: 2
self_train:
  score: 0.8
  overlap: 0.3
  every: 2
  steps: 150
# Training frames mirrored, zoomed by up to a quarter and colour-jittered, so that an object is learnt from its shape
# more than from the training look's colours and sizes: higher mask AP on both looks over three seeds, the zoom
# buying it (docs/results.md, "Augmented pre-training").
augment:
  flip: 0.5
  scale: 0.25
  brightness: 0.4
  contrast: 0.4
  saturation: 0.4
  hue: 0.1
