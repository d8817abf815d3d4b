name: autolaparo
source:
  adapter: autolaparo
  root: ${oc.env:ENDO3R_RAW,data/raw}/autolaparo
  options: {}            # endo3r.data.autolaparo.Options: video_glob, stride
stages: [optical_flow, video_depth, pack]
params: {}
