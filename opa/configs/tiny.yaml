# A model small enough for tests: 64 px, random-init ResNet-18 Mask R-CNN, few proposals.
model:
  segmenter: {backbone: resnet18, init: none, image_size: 64, proposals_detect: 50, rois_per_image: 32,
              detections_per_image: 4}
  generator: {hourglass_features: 8}
  entities: 3
clips: {size: 64, starts: random, start: 0, stride: 1, context: 1, horizon: 2}
val_clips: {size: 64, start: 0, stride: 1, context: 1, horizon: 2}
pretrain:
  segmenter: {backbone: resnet18, init: none, image_size: 64}
  steps: 2
  batch_size: 2
  viz: 0
  eval_every: 5
batch_size: 2
max_epochs: 1
log_images: 1
accelerator: cpu
# Stage 1 (D and G on cached detections) kept to a couple of steps.
staged: {epochs: 1, epoch_steps: 2}
