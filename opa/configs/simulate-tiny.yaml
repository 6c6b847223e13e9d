# A few small videos for a smoke test in seconds.
videos: 6
frames: 12
size: 64
max_height: 4
