# The "hard" look, for training across looks: floor and wall textures (tiles, noise,
# stripes, gradient, marble, wood, gravel, fabric), light colour and direction, ambient
# level and camera elevation, distance and azimuth randomised per video.
# configs/simulate-unseen.yaml holds out other values of all of these for test sets.
shapes: blocks
look: hard
