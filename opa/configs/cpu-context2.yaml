# configs/cpu.yaml with two context frames (frames 2 and 4 in, 6, 8, 10 predicted, as `opa evaluate --start 2
# clips.context=2` scores them): D is told each entity's motion (velocity), what already moves between the two
# frames is found by the flow and joins the segmenter's entities with its measured motion (model.movers), D
# changes that motion rather than the position (inertia), so it carries a fall on, and D is the relational,
# look-blind one (attention over the entities, masks only, features carried) that first learns alone on the
# cached detections for half the budget (staged.dynamics_share) with an L1 box term.
# Why the relational D: measured on two CPUs, 7 minutes, the quickstart's data and segmenter (docs/results.md,
# eleventh and twelfth sessions), x copy-last own test / unseen look:
#   slow float32 host (~240 stage-1 steps): this file 0.814 / 0.796 (2 seeds); the default D with movers and
#     inertia 0.839 / 0.765 (3 seeds); cpu.yaml at two frames alone 0.907 / 0.783 (3 seeds)
#   AVX512-BF16 host (~900 stage-1 steps): this file 0.729 / 0.705 (3 seeds); the default D with movers and
#     inertia 0.837 / 0.729 (2 seeds); cpu.yaml at two frames alone 0.772 / 0.697 (3 seeds)
# The default D's variant gains with few steps and loses with many; this one is the best on the own look on both
# and within 0.035 of the best on the unseen look on both.
# On this code (L_con's targets extrapolated, cpu.yaml's), runs/qs34's data and segmenter, seeds 0 / 1: 0.679 / 0.683
# own test, 0.711 / 0.681 unseen look (one frame, the same seeds: 0.684 / 0.728, 0.689 / 0.740; docs/results.md,
# twenty-second session).
include: cpu.yaml
clips: {context: 2}
val_clips: {context: 2, start: 2}
staged: {dynamics_share: 0.5}
model:
  movers: true
  # look-blind (inputs mask, features carry) and attending over the entities (interaction attention) as cpu.yaml's D
  dynamics: {velocity: true, inertia: true, reduce: 32, width: 32}
  loss: {pred_trains_dynamics: false, box_loss: l1, con_box: 3.0}
# cpu.yaml's learning-rate anneal (0.5: the rates fall linearly to zero over the second half of the training time,
# here all of stage 1, as the dynamics stage takes the first half) kept. On runs/qs27's data and segmenter, 7
# minutes, two seeds, base and annealed alternated (slow float32 host, docs/results.md, fifteenth session): MSE /
# copy-last 0.789 / 0.758 -> 0.773 / 0.739 own test, 0.763 / 0.817 -> 0.671 / 0.689 unseen look.
