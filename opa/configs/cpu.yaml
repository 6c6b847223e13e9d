# OPA on a 2-core CPU: 1500 steps, about 15 minutes without bfloat16 units (plus pre-training without --segmenter),
# 112 px, ResNet-18-FPN from random init. Staged: D and G train on the frozen segmenter's cached outputs.
schedule: staged
# bfloat16 where the CPU has bfloat16 units (AMX, AVX512-BF16), faster there; float32 elsewhere, where
# bf16 is slower (bench/train_step.py; docs/results.md, "The quickstart on a CPU with AVX512-BF16").
precision: auto
# share 1.0, every step a cached one: the segmenter frozen, a joint step sees the same at several times the cost
# (docs/results.md, "Averaged weights, no joint steps on a frozen segmenter"). Each video keeps the 8 cached frames
# where its pseudo labels move most (docs/results.md, "Long recordings cached by their moving window").
# No dynamics stage (dynamics_share 0): it made OPA worse (docs/results.md, "D attends over the entities by default").
staged: {share: 1.0, epoch_steps: 50, cache: {bf16: auto, window: 8}}
model:
  segmenter: {include: segmenter-cpu.yaml}  # the one pre-training trains (pretrain-seg-cpu.yaml)
  # D attends over the entities (the paper's D treats them independently): better on the training look, level on
  # the unseen one (docs/results.md, "D attends over the entities by default"). D reads masks, not RoIAlign
  # features, and carries the input's features on, so a look training never saw changes only the masks
  # (docs/results.md, "A look-blind D by default").
  dynamics: {latent: 64, hidden: 64, layers: 4, inputs: mask, features: carry, interaction: attention}
  # Each object is warped from the last real frame to its predicted box, masks sharpened on the frame's edges,
  # what objects uncover inpainted, the background left as copied (docs/results.md, "Sharp frames").
  generator: {hourglass_features: 32, hourglass_depth: 2, appearance: warp, mask_edges: guided, fill: inpaint,
              refine_background: false}
  copy_from: input
  # When predicting, an entity D moves less than 1 px per step stays put: such moves are mostly noise on blocks
  # at rest, and a sub-pixel shift blurs them (docs/results.md, "Held where it barely moves").
  hold_below: 1.0
  # Detections under 0.9 are not entities, so where the segmenter is unsure the frame is copied, not painted over
  # (docs/results.md, "Measured before issue 16"); lowered before training while the segmenter finds under 0.85 of
  # the val split's motion masks (docs/results.md, "How sure the segmenter is").
  min_score: 0.9
  min_score_keep: 0.85
  # The segmenter stays as pre-trained: OPA's joint steps train it on motion labels only and it lost objects at
  # rest (docs/results.md, "The segmenter held still").
  freeze_segmenter: true
  entities: 6
  association: nearest
  # L_con's targets are tracked from each entity's input box, sought where it was heading, so a D that pushes a
  # block onto its neighbour is not taught the neighbour's motion (docs/results.md, "L_con's box targets tracked";
  # "Targets sought where objects head").
  targets: extrapolated
  # con_box 100 (8 x the authors'): at 1.0 D learnt no motion (docs/results.md, "Measured before issue 16").
  loss: {c1: 1.0, c2: 1.0, alpha: 1.0, con_box: 100.0, con_patch: 0.01}
# --model simvp sized for a 2-core CPU: a step costs about half of OPA's cached one (bench/train_step.py).
simvp: {spatial: 16, temporal: 64, spatial_layers: 4, translator_layers: 3, kernels: [3, 5, 7, 11], groups: 4,
        lr: 0.001}
# Random clip starts: a recording has no common phase to fix a start at (docs/results.md, "Training on the paper's
# clip"). starts: motion helps recordings much longer than what moves in them (docs/results.md, "More data at the
# same budget, clips drawn where things move").
clips: {size: 112, starts: random, stride: 2, context: 1, horizon: 3}
val_clips: {size: 112, starts: fixed, start: 4, stride: 2, context: 1, horizon: 3}
# ema 0.98: the weights handed on are averaged over about 50 steps, steadier than the last ones (docs/results.md,
# "Averaged weights, no joint steps on a frozen segmenter"); anneal 0.5: rates fall to zero over the second half of
# the steps, so the run ends on settled weights (docs/results.md, "Empty slots skipped, and the learning rate annealed").
# lr_dynamics 3x the authors' (no-factor trains at it too): OPA better on the unseen look with each of three seeds
# (docs/results.md, "Where OPA's gap lies now").
optim: {lr_dynamics: 0.003, lr_generator: 0.001, lr_segmenter: 0.0001, decay: 0.99, ema: 0.98, anneal: 0.5}
# Without --segmenter the segmenter is pre-trained first with pretrain-seg-cpu.yaml's settings.
pretrain: {include: pretrain-seg-cpu.yaml}
# Steps are the budget, so a seed names one model on a machine kind (docs/results.md, "Training bounded by steps");
# max_minutes is a safety net that says when it stops a run early.
max_epochs: 200
max_steps: 1500
max_minutes: 30
batch_size: 4
