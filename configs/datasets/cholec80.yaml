name: cholec80
source:
  adapter: cholec80
  root: ${oc.env:ENDO3R_RAW,data/raw}/cholec80
  options: {}            # endo3r.data.cholec80.Options: video_glob, stride, count_slack (e.g. stride: 25 = 1 fps of 25 fps video)
stages: [rectify, optical_flow, video_depth, pack]   # monocular: rectify = centre-crop + resize
params: {}               # stage defaults: pseudo-depth from Depth Anything V2 (weights needed)
