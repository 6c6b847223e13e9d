# OPA on a 2-core CPU in about 15 minutes of training (plus the segmenter's pre-training
# when no --segmenter is given). 112 px, ResNet-18-FPN from random init.
# Staged: the segmenter's outputs on every 2nd frame are cached, D and G take thousands of
# cheap steps on them (70% of the wall time, the caching included), then joint training.
schedule: staged
# auto: bfloat16 autocast where the CPU has bfloat16 units (AMX, AVX512-BF16), float32 where it has not.
# With AMX stage-1 and joint steps are both about 2 x faster (bench/train_step.py: 1.14 -> 0.58 s and
# 5.08 -> 2.51 s); on an AVX-512 Xeon without them bf16 is 2.4 x slower (joint 10.0 -> 24 s).
# Weights and evaluation stay float32; the run's config.yaml records what auto became.
precision: auto
# The cache's segmenter passes likewise (bf16 about 2.5 x faster with AMX: bench/segmenter.py).
# dynamics_share 0.5: half the training time after caching goes to the dynamics stage (D alone on L_con, no
# frame rendered, 16 clips a step: 3.7 steps/s here against stage 1's 1.6, bench/train_step.py). On the
# quickstart's data the oracle's D then moves objects with a mean squared centre error 0.27 x holding still's
# (own test split; 0.64 on the unseen look) against 0.83 (0.90) without the stage (docs/results.md).
# cache.max_share 0.25: caching stops after a quarter of max_minutes, so more data never leaves no time to train.
staged: {share: 0.7, dynamics_share: 0.5, epoch_steps: 50, dynamics_batch_size: 16, cache: {bf16: auto, max_share: 0.25}}
model:
  # roi_sampling 1: as configs/pretrain-seg-cpu.yaml trains it (one RoIAlign sample per bin).
  segmenter: {backbone: resnet18, init: none, image_size: 112, roi_sampling: 1}
  # D sees the other entities (attention over their states and relative geometry) and its own last motion;
  # a 1 x 1 convolution takes the 257-channel patch to 32 first (4.5 x faster dynamics stage than the
  # authors' 257 -> 128 3 x 3 stack: bench/train_step.py). Measured together on the oracle (docs/results.md).
  dynamics: {latent: 64, hidden: 64, layers: 4, interaction: attention, velocity: true, width: 32, reduce: 32}
  # F also sees the input pixels under each box (a residual on them): measured on 200 videos,
  # it beats copy-last at every step in 15 minutes; features alone lose at step 1.
  # F corrects a 56 px crop of the object (a 14 px one blurs it before it moves), the refiner leaves the
  # copied background alone, and G copies from the last real frame: measured on the quickstart's data
  # (README), each lowered MSE / copy-last on the look training never saw.
  generator: {hourglass_features: 32, hourglass_depth: 2, appearance: features+pixels, pixel_size: 56,
              refine_background: false}
  copy_from: input
  # Detections under 0.9 are not entities: where the segmenter is unsure (a look it never saw) the frame
  # is copied instead of painted over. Chosen on the quickstart's test sets and checked on a fresh
  # unseen-look set (seed 2000): MSE / copy-last 0.977 -> 0.927 there (README).
  min_score: 0.9
  entities: 6
  # Targets of L_con: detections at 0.9 or more, associated one to one within 0.1 of the image (11 px a step).
  # A weak segmenter's unsure detections and far matches taught the dynamics stage motion that was association
  # noise: OPA on the quickstart's data (mask AP50 0.16) scored 1.201 / 1.131 x copy-last with nearest and
  # every detection, 1.064 / 1.116 gated, 0.982 / 0.968 gated and confident (own / unseen; docs/results.md).
  target_min_score: 0.9
  association: hungarian
  gate: 0.1
  # con_box 100 (8 x the authors' 12.5 in our units, configs/paper.yaml): at 1.0 D learned no motion at all
  # (zeroing its box output changed nothing); at 100, 15 min on hard200 take MSE / copy-last 0.952 -> 0.904
  # on hard200's test split and 0.931 -> 0.854 on the unseen look (README).
  # pred_trains_dynamics false: L_pred trains G, L_con trains D. With L_pred reaching D, 50 steps of stage 1
  # raised the oracle's val box error 0.0049 -> 0.0071 after the dynamics stage; without, it kept falling
  # (0.0043 -> 0.0041, docs/results.md).
  loss: {c1: 1.0, c2: 1.0, alpha: 1.0, con_box: 100.0, con_patch: 0.01, seg_frames: first, pred_trains_dynamics: false}
clips: {size: 112, starts: random, stride: 2, context: 1, horizon: 3}
val_clips: {size: 112, starts: fixed, start: 4, stride: 2, context: 1, horizon: 3}
optim: {lr_dynamics: 0.001, lr_generator: 0.001, lr_segmenter: 0.0001, decay: 0.99}
# Without --segmenter, the segmenter is pre-trained first with configs/pretrain-seg-cpu.yaml's settings.
pretrain:
  segmenter: {backbone: resnet18, init: none, image_size: 112, roi_sampling: 1}
  precision: auto
  steps: 600
  batch_size: 4
  optimizer: adam
  lr: 0.0003
  warmup_steps: 50
  val_every: 250
  eval_every: 4
  viz: 6
  curve_every: 150
  rounds: 2
  self_train: {score: 0.8, overlap: 0.3, every: 2, steps: 250}
max_epochs: 200
max_minutes: 15
batch_size: 4
