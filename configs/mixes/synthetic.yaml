# The embedded default: synthetic stereo endoscopy with exact ground truth (generated on first use).
# Used by `make prepare-data`, the demo and the tests; every loss term has supervision here.
datasets:
  - {name: synthetic, weight: 1.0}
params:                     # stage-param overrides for every dataset of this mix
  pack:
    clip_len: 8             # frames per training sample (the paper gives none; Spann3R trains on 5)
    stride: 1               # frame step inside a clip
