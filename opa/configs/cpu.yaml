# OPA on a 2-core CPU in about 15 minutes of training (plus the segmenter's pre-training
# when no --segmenter is given). 112 px, ResNet-18-FPN from random init.
# Staged: the segmenter's outputs on every 2nd frame are cached and D and G take their steps on them
# (the segmenter held fixed, so no joint stage: see staged.share).
schedule: staged
# auto: bfloat16 autocast where the CPU has bfloat16 units (AMX, AVX512-BF16), float32 where it has not.
# With AMX stage-1 and joint steps are both about 2 x faster (bench/train_step.py: 1.14 -> 0.58 s and
# 5.08 -> 2.51 s); on an AVX-512 Xeon without them bf16 is 2.4 x slower (joint 10.0 -> 24 s).
# Weights and evaluation stay float32; the run's config.yaml records what auto became.
precision: auto
# The cache's segmenter passes likewise (bf16 about 2.5 x faster with AMX: bench/segmenter.py).
# cache.max_share 0.25: caching stops after a quarter of max_minutes, so more data never leaves no time to train
# (the quickstart's 512 frames take 99 s of OPA's 105 s bound here).
# No dynamics stage by default (dynamics_share 0): with detected objects it made the quickstart's OPA worse here
# (1.025 / 1.123 x copy-last own / unseen against 0.986 / 0.898 on the same data and segmenter), though it
# teaches the oracle's D motion (centre error 0.27-0.45 x holding still's against 0.83): docs/results.md,
# which gives the overrides that turn it and the relational D on (with model.dynamics.inputs=mask: reading
# the features, its motion did not carry over to the unseen look, 2.1 x holding still's centre error).
# With the CPU segmenter heads (quickstart AP50 0.520), share 1.0 and ema 0.98 below, that relational D reading masks
# and carrying the features (model.dynamics.features=carry) gives OPA 0.808 / 0.862 x copy-last own test / unseen
# look over two seeds against the then default's (independent entities) 0.878 / 0.814 (docs/results.md, eighth session): better on the look it
# trained on, worse on the one it never saw, which is what counts; so unchanged. Again on this code, three seeds:
# 0.805 / 0.846 against interaction none's 0.869 / 0.815 (docs/results.md, nineteenth session); the attention alone,
# without the dynamics stage, is better on both (below).
# model.dynamics.inertia (D changes each entity's last motion, not its position) is off: with two context frames
# and that relational D's dynamics stage it gave 0.812 / 0.866 against 0.832 / 0.901, but this default D, which has
# no dynamics stage, carries the detections' jitter on (0.993 / 0.840 against 0.841 / 0.822; docs/results.md, tenth
# session).
# share 1.0: with the segmenter frozen (model.freeze_segmenter below) a joint step sees exactly what the cache holds,
# at 4 x a cached step's cost, so every step after caching is a cached one. Same data, segmenter and 7 minutes,
# two seeds (docs/results.md, seventh session): OPA 347 -> 370 steps, MSE / copy-last 0.910 -> 0.889 own test and
# 0.842 -> 0.845 unseen look. configs/paper.yaml keeps the joint stage (its segmenter trains).
# cache.window 8: each training video keeps the 8 cached frames (16 video frames at stride 2) where its pseudo labels
# saw most move. The quickstart's 16-frame videos have just 8 (nothing changes there); on 200 videos of 32 frames the
# 105 s bound then held 97-106 training videos rather than 41-51 whole ones, half of their frames at rest, and OPA's
# 7 minutes on the 200-video quickstart's data and segmenter went from 1.026 / 0.978 to 0.918 / 0.919 x copy-last on
# its test split and from 1.049 / 0.971 to 0.843 / 0.973 on the unseen look, seeds 0 / 1 (docs/results.md, sixteenth
# session).
staged: {share: 1.0, epoch_steps: 50, cache: {bf16: auto, max_share: 0.25, window: 8}}
model:
  # The one pre-training trains (configs/pretrain-seg-cpu.yaml includes the same file).
  segmenter: {include: segmenter-cpu.yaml}
  # interaction attention (each entity attends over the others, keys and values from the pair's relative geometry,
  # two layers; the paper's D is none, independent entities), no dynamics stage: on one frame, 7 minutes, runs/qs31's
  # data and segmenter, seeds 0 / 1 / 2 (docs/results.md, nineteenth session), MSE / copy-last own test / unseen
  # look: attention 0.782 / 0.793, 0.767 / 0.792, 0.808 / 0.876 (647 / 646 / 643 steps), none 0.852 / 0.783,
  # 0.883 / 0.842, 0.871 / 0.819 (780 / 709 / 686): means 0.786 / 0.820 against 0.869 / 0.815, better on the own
  # look with every seed, level on the unseen one (two seeds better, one worse); the matched objects' mean squared
  # centre error at step 1 on the unseen look 1.12-1.18 x holding still's against 1.48-1.69 (0.44-0.60 against
  # 0.69-0.75 at step 3), and SSIM at copy-last's (-0.0006 to +0.0029 own, 0.0000 to +0.0007 unseen, against
  # -0.0023 to -0.0045). With the features read (fifteenth session, runs/qs27) it had not been better on the
  # unseen look (0.809 against 0.778, two seeds).
  # inputs mask, features carry: D reads each entity's mask, never its RoIAlign features (so a look training never
  # saw changes nothing D sees but the masks) and keeps the input's features (no 256-channel decoder: 1.5 x the
  # steps). On runs/qs30's data and segmenter, 7 min, seeds 0 / 1 / 2 (docs/results.md, eighteenth session), MSE /
  # copy-last own test / unseen look: features+mask 0.859 / 0.905, 0.867 / 0.908, 0.894 / 0.883 (531 / 472 / 505
  # steps; step 1 on the unseen look 1.000 / 0.982 / 0.945, D moving resting blocks there: 1.12-1.38 x holding
  # still's centre error); mask 0.873 / 0.837, 0.900 / 0.872, 0.884 / 0.865 (794 / 704 / 649 steps; step 1 unseen
  # 0.870 / 0.894 / 0.861, centre 0.91-0.94). Better on the look training never saw with every seed, which is what
  # counts, worse on its own by 0.013 (means 0.886 / 0.858 against 0.873 / 0.899), SSIM 0.003-0.005 lower there.
  # step_input stays off (D is not told which predicted step it takes): set to 3 on runs/qs34's data and segmenter,
  # seeds 0 / 1, it made OPA worse (0.700 / 0.794 against 0.684 / 0.728 own test, 0.739 / 0.808 against 0.689 /
  # 0.740 unseen look), though it mends the oracle's step-1 overshoot (step 1 0.72-0.73 against 0.85-0.89 x
  # copy-last own; docs/results.md, twenty-second session).
  dynamics: {latent: 64, hidden: 64, layers: 4, inputs: mask, features: carry, interaction: attention}
  # Each object and its mask are drawn straight from the last real frame by one warp from its box to the
  # predicted one (appearance warp; F's correction on top), the masks sharpened on the frame's edges (guided)
  # and what objects uncover inpainted by OpenCV (fill inpaint); the refiner leaves the copied background
  # alone. Against the previous G (features+pixels, a 56 px crop, Psi) on the quickstart's data and segmenter,
  # 7 min each (docs/results.md, "Sharp frames"): OPA's MSE / copy-last 1.030 -> 1.011 own test and
  # 0.974 -> 0.913 on the unseen look, step 1 1.028 -> 0.964 and 0.978 -> 0.960; the oracle's 1.021 -> 0.876
  # and 0.964 -> 0.837 in 3 min.
  generator: {hourglass_features: 32, hourglass_depth: 2, appearance: warp, mask_edges: guided, fill: inpaint,
              refine_background: false}
  copy_from: input
  # Where the model predicts (not in training's steps), an entity D moves less than 1 px per step is drawn exactly
  # where it was found: D's small moves are mostly noise on blocks at rest, and a sub-pixel shift blurs a block.
  # Scored on three 7-minute OPAs of the quickstart's data and segmenter (2-core float32 host, docs/results.md,
  # thirteenth session), 0 -> 1: MSE / copy-last 0.853 -> 0.860, 0.866 -> 0.862 and 0.879 -> 0.867 own test,
  # 0.772 -> 0.767, 0.760 -> 0.743 and 0.789 -> 0.776 unseen look; SSIM 0.9157 -> 0.9197, 0.9119 -> 0.9183 and
  # 0.9122 -> 0.9188 own (copy-last 0.9185), 0.9409 -> 0.9440, 0.9376 -> 0.9419 and 0.9376 -> 0.9413 unseen
  # (copy-last 0.9432); the two-frame preset likewise (two seeds 0.798 / 0.785 -> 0.781 / 0.767). 0.5 gained
  # less SSIM, 1.5 and 2 lost MSE on the own look.
  # Held in training too, D learnt less (0.878 / 0.769 against 0.862 / 0.743 held only when predicting).
  hold_below: 1.0
  # Detections under 0.9 are not entities: where the segmenter is unsure (a look it never saw) the frame
  # is copied instead of painted over. Chosen on the quickstart's test sets and checked on a fresh
  # unseen-look set (seed 2000): MSE / copy-last 0.977 -> 0.927 there (docs/results.md).
  min_score: 0.9
  # min_score_keep 0.85: before training, min_score comes down (0.05 at a time, to 0.5 at the least) while the
  # segmenter finds under 0.85 of the val split's motion masks it finds at 0.5 (opa.training.calibrate; pseudo
  # labels, no annotation). How confident a segmenter is depends on its pre-training: the 80-video quickstart's
  # found 0.79 at 0.9 (of 0.83-0.86 at 0.5), so it keeps 0.9; the 200-video quickstart's 0.56 at 0.9 (of 0.79), and
  # at 0.9 its OPA's entities were 25-32 of the 95 moving test objects. At the 0.8 chosen for it, OPA's 7 minutes
  # on its data went from 0.918 / 0.919 to 0.889 / 0.879 x copy-last on its test split and from 0.843 / 0.973 to
  # 0.862 / 0.835 on the unseen look, seeds 0 / 1 (docs/results.md, seventeenth session).
  min_score_keep: 0.85
  # The segmenter stays as pre-trained (weights and BatchNorm statistics): OPA's few joint steps train it on the
  # flow's labels of the input frame, which mark only what moves there, and took the quickstart's segmenter from
  # 39 to 5-25 of the 60 test objects found (at rest, about-to-fall blocks among them). Frozen, on its data and
  # segmenter, 7 min, two seeds (docs/results.md, sixth session): OPA's MSE / copy-last 0.921 -> 0.910 own test
  # and 0.868 -> 0.842 unseen look, below copy-last at every step; SSIM 0.003 / 0.006 lower (more objects drawn).
  freeze_segmenter: true
  entities: 6
  association: nearest
  # L_con's box targets are tracked from each entity's input box, not found around D's predicted box: with the
  # authors' association a D that pushes a block onto its neighbour is taught the neighbour's motion. On the
  # quickstart's data and segmenter, 7 min, two seeds (docs/results.md, 2026-12-18): OPA's MSE / copy-last
  # 0.971 -> 0.921 own test and 0.909 -> 0.868 unseen look, step 1 1.130 / 1.033 -> 0.867 / 0.910 and
  # 1.108 / 1.039 -> 0.943 / 0.856: below copy-last at every step on both sets with both seeds.
  # extrapolated: each tracked target is sought where the target before was heading (its last step's motion
  # carried on), so a block that has fallen a block's height is not swapped for the block it fell past: on
  # runs/qs33's data and segmenter, 7 min, seeds 0 / 1 / 2 (docs/results.md, twenty-first session): MSE /
  # copy-last 0.788 / 0.796 / 0.820 -> 0.772 / 0.768 / 0.840 own test, 0.875 / 0.851 / 0.904 -> 0.814 / 0.834 /
  # 0.875 unseen look (better with every seed there); falling objects' targets beyond 5 px at step 3 11 -> 7 of 24.
  targets: extrapolated
  # con_box 100 (8 x the authors' 12.5 in our units, configs/paper.yaml): at 1.0 D learned no motion at all
  # (zeroing its box output changed nothing); at 100, 15 min on hard200 take MSE / copy-last 0.952 -> 0.904
  # on hard200's test split and 0.931 -> 0.854 on the unseen look (docs/results.md).
  loss: {c1: 1.0, c2: 1.0, alpha: 1.0, con_box: 100.0, con_patch: 0.01, seg_frames: first}
# --model simvp (opa/baselines/simvp.py, after Gao et al. 2022): sized for a 2-core CPU, 0.64 M weights (the paper's
# Moving MNIST model has hid_S 64, hid_T 256, N_T 8). bench/train_step.py --config configs/cpu.yaml --steps 15
# method=simvp: 0.28 s/step at batch 4, 112 px, float32, 2 threads (nofactor: 0.07 s; OPA's stage 1: 1.14 s),
# so about 3200 steps in max_minutes 15. Doubling temporal or spatial made it 2-3 x slower.
simvp: {spatial: 16, temporal: 64, spatial_layers: 4, translator_layers: 3, kernels: [3, 5, 7, 11], groups: 4,
        lr: 0.001}
# Random starts: clips.starts=fixed (the paper's clip, frames 4-10) gives the relational, look-blind D with true
# objects 0.730 / 0.813 x copy-last own / unseen over 3 seeds (random: 0.857 / 0.905), but OPA with the quickstart's
# segmenter 0.990 / 0.847 and 0.968 / 1.040 over 2 seeds (random: 0.951 / 0.895), and a recording has no common
# phase to fix a start at (docs/results.md, "Training on the paper's clip").
# Not starts: motion (drawn by how much the pseudo labels' flow masks move in the clip): on 200 videos of 32
# frames, which come to rest by frame 20, it took OPA from 0.929 / 0.920 to 0.910 / 0.867 x copy-last own test /
# unseen look over two seeds, but on the quickstart's 80 videos of 16 frames from 0.864 / 0.793 to 0.877 / 0.835
# (docs/results.md, ninth session). Set it for recordings much longer than what moves in them.
clips: {size: 112, starts: random, stride: 2, context: 1, horizon: 3}
val_clips: {size: 112, starts: fixed, start: 4, stride: 2, context: 1, horizon: 3}
# ema 0.98: the model a run hands on (validation, best.ckpt, last.ckpt) is the moving average of its weights over
# about the last 50 steps (fewer in a run's first few hundred: opa/training/ema.py). Without it the validation MSE
# wandered 0.0068-0.0092 between epochs and the test score of the last weights 0.83-0.99 x copy-last by seed; with
# it, on the same data, segmenter and 7 minutes (share 1.0 as above), OPA's two seeds 0.877 / 0.879 own test and
# 0.821 / 0.807 unseen look (without: 0.917 / 0.861, 0.865 / 0.825).
# anneal 0.5: over the second half of the training time every learning rate falls linearly to zero. Two 7-minute
# runs of one seed that differed only in where they stopped (278 and 301 steps of the same batches) scored 0.818 /
# 0.768 and 0.869 / 0.852 x copy-last own test / unseen look: at a constant rate the last weights wander by more
# than the budget's steps buy. Annealed, on the same data, segmenter and 7 minutes (2-core float32 host, two seeds,
# docs/results.md, fourteenth session): 0.863 / 0.819 own, 0.790 / 0.753 unseen against 0.870 / 0.869 and
# 0.826 / 0.852 (322 / 285 steps against 322 / 301).
optim: {lr_dynamics: 0.001, lr_generator: 0.001, lr_segmenter: 0.0001, decay: 0.99, ema: 0.98, anneal: 0.5}
# Without --segmenter, the segmenter is pre-trained first with configs/pretrain-seg-cpu.yaml's settings
# (read from that file: one copy of them).
pretrain: {include: pretrain-seg-cpu.yaml}
max_epochs: 200
max_minutes: 15
batch_size: 4
