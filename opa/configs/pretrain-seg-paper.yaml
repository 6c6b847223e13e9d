# The authors' segmenter fine-tuning (arXiv:2105.02799): ResNet-50-FPN from COCO weights,
# 3000 iterations of 2 images, lr 2.5e-4 (Detectron2's SGD), 128 RoIs per image.
# Needs torchvision's maskrcnn_resnet50_fpn_coco-bf2d0c1e.pth in TORCH_HOME/hub/checkpoints
# (or segmenter.weights=PATH). Meant for a GPU: accelerator=gpu precision=16-mixed.
segmenter:
  backbone: resnet50
  init: coco
  image_size: 112
  rois_per_image: 128
steps: 3000
batch_size: 2
optimizer: sgd
lr: 0.00025
weight_decay: 0.0001
warmup_steps: 100
skip_empty: true
val_every: 500
eval_split: test
eval_every: 1
viz: 8
