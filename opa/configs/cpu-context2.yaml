# configs/cpu.yaml with two context frames (frames 2 and 4 in, 6, 8, 10 predicted, as `opa evaluate --start 2
# clips.context=2` scores them): D is told each entity's motion (velocity), what already moves between the two
# frames is found by the flow and joins the segmenter's entities with its measured motion (model.movers), and D
# changes that motion rather than the position (inertia), so it carries a fall on. On the quickstart's data and
# segmenter, 7 minutes, three seeds: 0.839 / 0.765 x copy-last own test / unseen look, step 1 0.80 / 0.74, against
# 0.907 / 0.783 and 0.93 / 0.90 for cpu.yaml with two context frames alone (docs/results.md, eleventh session).
include: cpu.yaml
clips: {context: 2}
val_clips: {context: 2, start: 2}
model:
  movers: true
  dynamics: {velocity: true, inertia: true}
