name: hamlyn
source:
  adapter: hamlyn
  root: ${oc.env:ENDO3R_RAW,data/raw}/hamlyn
  options: {}            # endo3r.data.hamlyn.Options: sequence_glob, left_dir, right_dir, depth_dir, image_ext, depth_ext, intrinsics, K, extrinsics, baseline_mm, max_valid_mm, baseline_range_mm, sequences
stages: [rectify, stereo_depth, optical_flow, video_depth, pack]
params:                # per-dataset stage params (override configs/stages/*.yaml)
  video_depth: {backend: none}        # evaluation set: rectify only centre-crops and resizes (already rectified)
  pack:
    supervision: {metric: true}
