"""Planning a campaign: feasible configurations (limits, SMR visibility, clearance), D-optimal
selection (``solver.design``) and the order the arm visits them in."""
