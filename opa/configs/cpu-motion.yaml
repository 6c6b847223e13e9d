# configs/cpu.yaml with the relational, look-blind D and its dynamics stage: for when where each object goes (its
# box, for a planner) and frames as sharp as the input matter more than the last bit of MSE on a look training never
# saw. D attends over the entities (keys and values from each pair's relative geometry), is told each entity's last
# motion (velocity; at rest at the input frame), and first learns alone on the cached detections for half the budget
# (staged.dynamics_share) with an L1 box term, not from the frames (pred_trains_dynamics false).
# On runs/qs31's data and segmenter (the quickstart's), 7 minutes, seeds 0 / 1 / 2, the 2-core float32 host
# (docs/results.md, nineteenth session), against cpu.yaml with the same seeds:
#   MSE / copy-last own test    0.831 / 0.807 / 0.778, mean 0.805   (cpu.yaml 0.852 / 0.883 / 0.871, mean 0.869)
#   MSE / copy-last unseen look 0.887 / 0.843 / 0.808, mean 0.846   (cpu.yaml 0.783 / 0.842 / 0.819, mean 0.815)
#   matched objects' mean squared centre error / holding every box still's, steps 1-3, unseen look:
#     0.96-1.03 / 0.68-0.75 / 0.44-0.49                             (cpu.yaml 1.48-1.69 / 0.82-0.95 / 0.69-0.75)
#   SSIM - copy-last's +0.0001 to +0.0020 own, +0.0002 to +0.0017 unseen (cpu.yaml -0.0023 to -0.0035, -0.0023 to -0.0045)
# Better boxes at every step on both looks and sharper frames, better MSE on its own look; 0.03 worse MSE on the
# unseen look (and 0.05 over the eighth session's two seeds), which is what cpu.yaml is chosen by, so it stays the
# default and this is the preset for boxes.
include: cpu.yaml
staged: {dynamics_share: 0.5}
model:
  # look-blind (inputs mask, features carry) as cpu.yaml's D
  dynamics: {velocity: true, interaction: attention, reduce: 32, width: 32}
  # L1 against L2 (con_box 100, cpu.yaml's) with this D, seed 0: 0.831 / 0.887 against 0.901 / 0.723, centre step 1
  # 0.90 / 0.96 against 1.35 / 1.35 x holding still's, SSIM +0.0001 / +0.0002 against -0.0063 / +0.0009.
  loss: {pred_trains_dynamics: false, box_loss: l1, con_box: 3.0}
