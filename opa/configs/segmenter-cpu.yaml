# The segmenter for a 2-core CPU: one copy, included by pretrain-seg-cpu.yaml (what pre-training trains) and
# cpu.yaml (what OPA's model is built as, so that the pre-trained segmenter.pt fits it).
# ResNet-18-FPN at 112 px from random init (no pretrained weights are on such a machine). One RoIAlign sample per
# bin: RoIAlign's backward was the largest part of a step (bench/segmenter.py). Heads sized for the CPU (box head
# 256 wide, mask head 128, 64 RoIs per image): more steps in the same time and a better mask AP than torchvision's
# sizes (docs/results.md, "A segmenter sized for the CPU").
backbone: resnet18
init: none
image_size: 112
roi_sampling: 1
rois_per_image: 64
size_divisible: 16
box_head_width: 256
mask_head_width: 128
# A learnt scale and shift in place of BatchNorm: at four frames a batch, BatchNorm's batch statistics cost 0.14 of
# mask AP50 on the own look (docs/results.md, "BatchNorm in pre-training").
norm: affine
