# The "hard" look: floor and wall textures, lights and a small camera jitter randomised per video.
shapes: blocks
look: hard
