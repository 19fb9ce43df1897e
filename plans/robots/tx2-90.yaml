# Staubli TX2-90 (6 axes, 1000 mm reach), modified DH (Craig), mm / deg.
# Row i holds Craig's alpha_{i-1}, a_{i-1} and theta_i, d_i:
#   T_i = Rx(alpha) · Tx(a) · Ry(beta) · Rz(theta + q_i) · Tz(d)
# Geometry from Staubli's published dimensions as in the ROS-Industrial support package
# (staubli_experimental/staubli_tx2_90_support, tx2_90_macro.xacro): joint 1 478 mm above the
# mounting face, shoulder offset 50, upper arm 425, elbow offset 50 along the axis of joints 2-3,
# forearm 425, wrist centre to flange 100. Joint readings are the controller's (zero: arm upright);
# these rows reproduce that URDF's flange pose exactly (tests/test_planner.py checks it).
# Joints 2 and 3 are parallel: in MDH the Hayati beta sits on joint 3's row (the rotation between
# the two axes about the common normal's y). Limits are the controller's axis ranges.
# The base frame is the mounting face (the floor for the clearance checks); Staubli's world frame
# is 478 mm above it, where joint 1's frame is.
name: Staubli TX2-90
convention: mdh
joints:
  - {alpha: 0,   a: 0,   theta: 0,   d: 478, limits: [-180, 180]}
  - {alpha: -90, a: 50,  theta: -90, d: 0,   limits: [-130, 147.5]}
  - {alpha: 0,   a: 425, theta: 90,  d: 50,  beta: 0, limits: [-145, 145]}
  - {alpha: 90,  a: 0,   theta: 0,   d: 425, limits: [-270, 270]}
  - {alpha: -90, a: 0,   theta: 0,   d: 0,   limits: [-115, 140]}
  - {alpha: 90,  a: 0,   theta: 0,   d: 100, limits: [-270, 270]}
# Three 1.5" SMR nests on a plate bolted to the ISO flange: 80 mm posts, 50 mm from the flange
# axis, 120 degrees apart (side 87 mm). Flange frame (z out of the flange), mm.
smrs:
  - [50.0, 0.0, 80.0]
  - [-25.0, 43.301, 80.0]
  - [-25.0, -43.301, 80.0]
# Capsule envelope of the links for the planner's clearance checks (cell/planning/clearance.py): radius of
# the body each joint moves (turret, upper arm, elbow, forearm, wrist, flange), mm.
collision:
  radii_mm: [110, 85, 75, 60, 50, 45]
  floor_clearance_mm: 50
  self_clearance_mm: 15
