# Segmenter pre-training that finishes in about 10 minutes on a 2-core CPU.
# No pretrained weights are on such a machine, so the Mask R-CNN starts from random init.
segmenter:
  backbone: resnet18
  init: none
  image_size: 112
steps: 450
batch_size: 4
optimizer: adam
lr: 0.0003
warmup_steps: 50
grad_clip: 10.0
skip_empty: true
val_every: 150
eval_split: test
eval_every: 2
viz: 6
