# piezoctl: configs/paper.yaml with Section 5's mismatch the other way round.
#
# Eq 60 puts a1 = 1.65e3 in the simulation plant and the "error parameter
# a1 = 6.50e2" in the controllers' nominal model; that is configs/paper.yaml and
# the embedded default.  This config swaps them, nominal model a1 = 1650 (the
# identified eq 4) around a virtual stage with a1 = 650: the reading piezoctl
# used before it followed eq 60.  Kept to compare the two readings; every other
# section takes paper.yaml's values.

model: {a1: 1.65e3, a2: 5.19e5, b: 5.53e5}    # nominal model = eq 4
stage:
  model: {a1: 650, a2: 5.19e5, b: 5.53e5}     # virtual stage: a1 = 650
