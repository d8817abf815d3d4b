name: synthetic
source:
  adapter: synthetic_npz
  root: ${oc.env:ENDO3R_RAW,data/raw}/synthetic
  options: {}            # endo3r.data.synthetic_npz.Options: glob, sequences
  generate: {sequences: 2, frames: 48}   # rendered into root on first use (stages.GenerateConfig)
stages: [rectify, stereo_depth, optical_flow, video_depth, pack]
params:                # per-dataset stage params (override configs/stages/*.yaml)
  video_depth: {backend: stereo}      # every loss term supervised, with nothing downloaded
  pack:
    supervision: {metric: true}
