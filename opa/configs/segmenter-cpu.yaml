# The segmenter for a 2-core CPU: one copy, included by pretrain-seg-cpu.yaml (what pre-training trains) and
# cpu.yaml (what OPA's model is built as, so that the pre-trained segmenter.pt fits it).
# ResNet-18-FPN at 112 px from random init (no pretrained weights are on such a machine).
# One RoIAlign sample per bin: RoIAlign's backward was the largest part of a step (bench/segmenter.py).
# Heads sized for the CPU: a float32 pre-training step on the quickstart's data took 2.12 s with torchvision's
# heads (box head 1024 wide, mask head 256, 128 RoIs per image, the batch padded to 128 px) and 1.28 s with
# these (torch.profiler: the box head's 12544 x 1024 matrix products and RoIAlign's backward over 512 RoIs were
# 30% of the step). In the quickstart's 7.5 minutes of float32 pre-training on a CPU without bfloat16 units that
# is 311 steps instead of 178, and mask AP50 0.449 instead of 0.232 (docs/results.md, "A segmenter sized for the CPU").
backbone: resnet18
init: none
image_size: 112
roi_sampling: 1
rois_per_image: 64
size_divisible: 16
box_head_width: 256
mask_head_width: 128
