# Stage `pack` (stages/pack.py): webdataset shards of clips with per-sample supervision flags.
params:
  clip_len: 8              # frames per sample (mixes override)
  stride: 1                # frame step inside a clip
  clip_step: 0             # 0 = non-overlapping clips
  samples_per_shard: 64
  depth_source: auto       # depth.npy: auto (GT where rectify has it, else stereo_depth), gt, stereo
  supervision:             # what a dataset may supervise; each flag also needs its labels (datasets override)
    conf: true
    flow: true
    depth: true
    metric: false
