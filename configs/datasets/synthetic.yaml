name: synthetic
source:
  adapter: synthetic_npz
  root: ${oc.env:ENDO3R_RAW,data/raw}/synthetic
  options: {}            # endo3r.data.synthetic_npz.Options: glob, sequences
stages: [rectify, stereo_depth, optical_flow, video_depth, pack]
params: {}
