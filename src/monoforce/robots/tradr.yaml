# TRADR: two tracks, about 1.2 x 0.6 m, 40 kg (extents match ../shared/robots/tradr.obj).
# base_link 0.07 m above the track bottoms, x forward, y left, z up. Every point has the same mass.
name: tradr
mass: 40.0
track_width: 0.44
slip_scale: 0.05
body:
  size: [0.70, 0.32, 0.35]
  center: [0.0, 0.0, 0.275]
  spacing: 0.12
tracks:
  - {name: left_track,  side: 1,  center: [0.0,  0.22, 0.05], length: 0.96, radius: 0.12, width: 0.14, n_along: 24, n_across: 2}
  - {name: right_track, side: -1, center: [0.0, -0.22, 0.05], length: 0.96, radius: 0.12, width: 0.14, n_along: 24, n_across: 2}
