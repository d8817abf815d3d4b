name: scared
source:
  adapter: scared
  root: ${oc.env:ENDO3R_RAW,data/raw}/scared
  options: {}            # endo3r.data.scared.Options: dataset_glob, keyframe_glob, video, frame_data, scene_points, calibration, frame_data_regex, scene_points_name, sequences
stages: [rectify, stereo_depth, optical_flow, video_depth, pack]
params:                # per-dataset stage params (override configs/stages/*.yaml)
  video_depth: {backend: none}        # GT depth and pose: no pseudo-labels needed
  pack:
    supervision: {metric: true}
