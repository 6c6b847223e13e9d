# OPA on a 2-core CPU in about 15 minutes of training (plus the segmenter's pre-training
# when no --segmenter is given). 112 px, ResNet-18-FPN from random init.
# Staged: the segmenter's outputs on every 2nd frame are cached, D and G take thousands of
# cheap steps on them (70% of the wall time, the caching included), then joint training.
schedule: staged
staged: {share: 0.7, epoch_steps: 50}
model:
  segmenter: {backbone: resnet18, init: none, image_size: 112}
  dynamics: {latent: 64, hidden: 64, layers: 4}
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
  association: nearest
  loss: {c1: 1.0, c2: 1.0, alpha: 1.0, con_box: 1.0, con_patch: 0.01, seg_frames: first}
clips: {size: 112, starts: random, stride: 2, context: 1, horizon: 3}
val_clips: {size: 112, starts: fixed, start: 4, stride: 2, context: 1, horizon: 3}
optim: {lr_dynamics: 0.001, lr_generator: 0.001, lr_segmenter: 0.0001, decay: 0.99}
pretrain:
  segmenter: {backbone: resnet18, init: none, image_size: 112}
  steps: 450
  batch_size: 4
  optimizer: adam
  lr: 0.0003
  warmup_steps: 50
  val_every: 150
  viz: 6
max_epochs: 200
max_minutes: 15
batch_size: 4
