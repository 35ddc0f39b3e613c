# Clearpath Husky: four-wheel skid-steer, 0.99 x 0.67 m, 50 kg; wheel radius 0.165 m,
# wheelbase 0.512 m, wheel centre lines 0.555 m apart. base_link at the axle height.
# Wheels are modelled by points on their rims moving with the wheel surface speed (like short tracks).
name: husky
mass: 50.0
track_width: 0.555
slip_scale: 0.05
body:
  size: [0.99, 0.43, 0.20]
  center: [0.0, 0.0, 0.09]
  spacing: 0.15
wheels:
  - {name: front_left_wheel,  side: 1,  center: [0.256,  0.2775, 0.0], radius: 0.165, width: 0.11, n_around: 14, n_across: 2}
  - {name: front_right_wheel, side: -1, center: [0.256, -0.2775, 0.0], radius: 0.165, width: 0.11, n_around: 14, n_across: 2}
  - {name: rear_left_wheel,   side: 1,  center: [-0.256,  0.2775, 0.0], radius: 0.165, width: 0.11, n_around: 14, n_across: 2}
  - {name: rear_right_wheel,  side: -1, center: [-0.256, -0.2775, 0.0], radius: 0.165, width: 0.11, n_around: 14, n_across: 2}
