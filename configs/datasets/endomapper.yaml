name: endomapper
source:
  adapter: endomapper
  root: ${oc.env:ENDO3R_RAW,data/raw}/endomapper
  options: {}            # endo3r.data.endomapper.Options: sequence_glob, model_dir, image_dir, scale_to_mm, sequences
stages: [optical_flow, video_depth, pack]
params: {}
