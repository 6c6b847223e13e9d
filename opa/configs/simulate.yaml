# ShapeStacks-style falling stacks, as the paper's benchmark: cuboids, fixed look.
# opa simulate OUT --config configs/simulate.yaml [--videos N] [key=value ...]
videos: 20
frames: 32
size: 224
min_height: 2
max_height: 6
shapes: blocks
look: easy
stable_fraction: 0.0
vpsf_fraction: 0.5
unique_colors: true
timestep: 0.003
steps_per_frame: 42
fovy: 45.0
elevation: 15.0
seed: 0
splits: 0.8,0.1,0.1
workers: 1
shard: null
