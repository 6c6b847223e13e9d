# The model of "Object-centric Video Prediction without Annotation" (arXiv:2105.02799): 112 px, ResNet-50-FPN
# Mask R-CNN from COCO weights, patch 14, 3-step rollout from one frame, the authors' sizes; batch 1, Adam 1e-3,
# decay 0.99 per epoch, "trained until stopped". For a GPU: accelerator=gpu precision=16-mixed.
# The paper's schedule: every step joint, through Mask R-CNN.
schedule: joint
model:
  segmenter: {backbone: resnet50, init: coco, image_size: 112, rois_per_image: 128}
  dynamics: {feature_channels: 256, patch_size: 14, latent: 64, hidden: 64, layers: 4, resize: false}
  generator: {hourglass_features: 32, hourglass_depth: 2}
  entities: 6
  association: nearest
  # The authors' loss weights in our units: their 1e-3 on centre errors in pixels is 1e-3 * 112^2 on our boxes,
  # normalised by the 112 px image; patch features 1e-6 as theirs; the foreground term 1e-4.
  loss: {c1: 1.0, c2: 1.0, con_box: 12.544, con_patch: 1.0e-6, alpha: 1.0e-4}
clips: {size: 112, starts: fixed, start: 4, stride: 2, context: 1, horizon: 3}
val_clips: {size: 112, starts: fixed, start: 4, stride: 2, context: 1, horizon: 3}
optim: {lr_dynamics: 0.001, lr_generator: 0.001, lr_segmenter: 0.00025, decay: 0.99}
pretrain:
  segmenter: {backbone: resnet50, init: coco, image_size: 112, rois_per_image: 128}
  steps: 3000
  batch_size: 2
  optimizer: sgd
  lr: 0.00025
max_epochs: 1000
batch_size: 1
