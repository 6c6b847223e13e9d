# The "unseen" look, for test sets only: everything it draws is held out from the
# "hard" look (see docs/commands.md, `opa simulate`), so a model trained on hard is tested
# on floors and walls (brick, terrazzo, concrete, flagstone), light colours,
# light directions, ambient levels and camera poses it never saw.
# The same seed gives the same stacks in every look (only textures, lights and camera
# differ), so give a test set a seed its training set did not use:
#   opa simulate data/ss-unseen --config configs/simulate-unseen.yaml --videos 50 seed=1000
shapes: blocks
look: unseen
