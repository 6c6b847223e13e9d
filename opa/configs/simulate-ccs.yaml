# Mixed shapes (cuboids, cylinders, spheres); unstable by a centre-of-mass violation
# or a non-flat support (sphere or lying cylinder), half each.
shapes: ccs
vpsf_fraction: 0.5
look: hard
