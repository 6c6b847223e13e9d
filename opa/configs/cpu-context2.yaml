# configs/cpu.yaml with two context frames (frames 2 and 4 in, 6, 8, 10 predicted, as `opa evaluate --start 2
# clips.context=2` scores them). D is told each entity's motion (velocity) and changes it rather than the position
# (inertia), so it carries a fall on; what already moves between the two frames joins the segmenter's entities
# (movers); D first learns alone on the cached detections for half the budget with an L1 box term. Of the variants
# measured on a slow and a fast CPU this was the best on the training look on both and close to the best on the
# unseen look (docs/results.md, "What already moves, found by the flow"; "The quickstart on a CPU with AVX512-BF16").
include: cpu.yaml
clips: {context: 2}
val_clips: {context: 2, start: 2}
staged: {dynamics_share: 0.5}
model:
  movers: true
  # look-blind (inputs mask, features carry) and attending over the entities (interaction attention) as cpu.yaml's D
  dynamics: {velocity: true, inertia: true, reduce: 32, width: 32}
  loss: {pred_trains_dynamics: false, box_loss: l1, con_box: 3.0}
# cpu.yaml's learning-rate anneal is kept (here over all of stage 1, as the dynamics stage takes the first half):
# docs/results.md, "The quickstart on this code, D told of the other entities, two frames annealed".
