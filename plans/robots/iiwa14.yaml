# KUKA LBR iiwa 14 R820 (7 axes, 820 mm reach), standard DH, mm / deg.
# Geometry from KUKA's published dimensions (LBR iiwa specification, "Dimensions"): joint 2
# (shoulder) 360 mm above the mounting face, shoulder to elbow (joint 4) 420, elbow to wrist
# (joint 6) 400, wrist to the flange face 126. Every offset a is zero and consecutive axes are
# perpendicular (alpha +-90): no two consecutive axes are parallel, so no Hayati beta is needed.
# Joint readings are the controller's (zero: arm stretched upright, a singular configuration the
# planner never picks). Limits are the controller's axis ranges (A1-A7 +-170/120/170/120/170/120/175).
# The seventh axis makes the arm redundant: `cell compensate` keeps the arm's self-motion (the
# elbow's swivel about the shoulder-wrist line) where the controller's joints put it (docs/compensation.md).
name: KUKA LBR iiwa 14 R820
convention: dh
joints:
  - {a: 0, d: 360, theta: 0, alpha: -90, limits: [-170, 170]}
  - {a: 0, d: 0,   theta: 0, alpha: 90,  limits: [-120, 120]}
  - {a: 0, d: 420, theta: 0, alpha: 90,  limits: [-170, 170]}
  - {a: 0, d: 0,   theta: 0, alpha: -90, limits: [-120, 120]}
  - {a: 0, d: 400, theta: 0, alpha: -90, limits: [-170, 170]}
  - {a: 0, d: 0,   theta: 0, alpha: 90,  limits: [-120, 120]}
  - {a: 0, d: 126, theta: 0, alpha: 0,   limits: [-175, 175]}
# Three 1.5" SMR nests on a plate bolted to the flange: 80 mm posts, 50 mm from the flange axis,
# 120 degrees apart (side 87 mm). Flange frame (z out of the flange), mm.
smrs:
  - [50.0, 0.0, 80.0]
  - [-25.0, 43.301, 80.0]
  - [-25.0, -43.301, 80.0]
# Capsule envelope of the links for the planner's clearance checks (cell/planning/clearance.py):
# radius of the body each joint moves, mm (the iiwa's links are ~120-160 mm across).
collision:
  radii_mm: [80, 80, 70, 70, 60, 55, 45]
  floor_clearance_mm: 50
  self_clearance_mm: 15
