# Universal Robots UR5 (6 joints, 850 mm reach), standard DH as Universal Robots publish it,
# mm / deg: d1 89.159, a2 -425, a3 -392.25, d4 109.15, d5 94.65, d6 82.3; alpha 90 0 0 90 -90 0.
# Joints 2, 3 and 4 are parallel: joints 2 and 3 carry the Hayati beta (the identifier then finds
# the d of the parallel joints dependent and holds them). Limits: every joint turns +-360 deg.
# One 1.5" SMR about 31 mm along the flange's z axis (the public UR5 tracker data set; its
# positions are in the robot base frame, so the registered base comes out near identity and is
# identified like any other, which the data resolve as well as the tracker's registration).
name: Universal Robots UR5
convention: dh
joints:
  - {a: 0,       d: 89.159, theta: 0, alpha: 90,  limits: [-360, 360]}
  - {a: -425,    d: 0,      theta: 0, alpha: 0,   beta: 0, limits: [-360, 360]}
  - {a: -392.25, d: 0,      theta: 0, alpha: 0,   beta: 0, limits: [-360, 360]}
  - {a: 0,       d: 109.15, theta: 0, alpha: 90,  limits: [-360, 360]}
  - {a: 0,       d: 94.65,  theta: 0, alpha: -90, limits: [-360, 360]}
  - {a: 0,       d: 82.3,   theta: 0, alpha: 0,   limits: [-360, 360]}
smrs:
  - [0.0, 0.0, 31.0]
