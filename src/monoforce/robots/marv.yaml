# MARV: tracked robot with two main tracks and four flippers (angles are inputs).
# base_link at the height of the main track axles, x forward, y left, z up. Units: m, kg.
# About 1.06 x 0.57 m with flippers horizontal; every point has the same mass.
name: marv
mass: 60.0
track_width: 0.36        # distance between the main track centre lines
slip_scale: 0.05         # v_s of the regularized Coulomb friction, m/s
body:
  size: [0.60, 0.34, 0.25]
  center: [0.0, 0.0, 0.075]
  spacing: 0.12
tracks:
  - {name: left_track,  side: 1,  center: [0.0,  0.18, 0.0], length: 0.42, radius: 0.09, width: 0.10, n_along: 20, n_across: 2}
  - {name: right_track, side: -1, center: [0.0, -0.18, 0.0], length: 0.42, radius: 0.09, width: 0.10, n_along: 20, n_across: 2}
flippers:   # direction +1: points forward (+x) at angle 0; positive angle raises the tip
  - {name: flipper_fl, side: 1,  joint: [0.21,  0.27, 0.0], direction: 1,  length: 0.28, radius_joint: 0.09, radius_tip: 0.04, n_along: 12}
  - {name: flipper_fr, side: -1, joint: [0.21, -0.27, 0.0], direction: 1,  length: 0.28, radius_joint: 0.09, radius_tip: 0.04, n_along: 12}
  - {name: flipper_rl, side: 1,  joint: [-0.21,  0.27, 0.0], direction: -1, length: 0.28, radius_joint: 0.09, radius_tip: 0.04, n_along: 12}
  - {name: flipper_rr, side: -1, joint: [-0.21, -0.27, 0.0], direction: -1, length: 0.28, radius_joint: 0.09, radius_tip: 0.04, n_along: 12}
