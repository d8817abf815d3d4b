# Stage `optical_flow` (stages/optical_flow.py): forward/backward flow + validity between frames t and t+s.
params:
  backend: dis      # dis (OpenCV DIS, no weights) | raft (torchvision RAFT from a local weights file)
  strides: [1]      # must contain every pack.stride of the mixes you prepare
  dis: {}           # endo3r.backends.optical_flow.DISParams: preset, finest_scale, fb_alpha, fb_beta
  raft:
    model: raft_large
    weights: ""     # e.g. weights/raft_large_C_T_SKHT_V2-ff5fadd5.pth ; its sha256 enters the cache key
    num_flow_updates: 12
runtime:
  device: cpu
  batch_size: 4
  threads: 2        # DIS pairs in parallel
