name: scared
source:
  adapter: scared
  root: ${oc.env:ENDO3R_RAW,data/raw}/scared
  # The SCARED train split (datasets 1-7); the test split (8, 9) is `scared_test`, which only evaluation prepares.
  # `dataset*` also matches the underscore-less re-packaging (dataset1, ...).
  options: {dataset_glob: "dataset*[1-7]"}   # endo3r.data.scared.Options: dataset_glob, keyframe_glob, video, frame_data, scene_points, calibration, frame_data_regex, scene_points_name, baseline_range_mm, sequences
stages: [rectify, stereo_depth, optical_flow, video_depth, pack]
# exclude: [dataset4_keyframe1]   # sequence ids left out of every stage and of evaluation (broken ones); default none
params:                # per-dataset stage params (override configs/stages/*.yaml)
  video_depth: {backend: none}        # GT depth and pose: no pseudo-labels needed
  pack:
    supervision: {metric: true}
    # depth.npy: the dataset's GT (auto). The paper trains SCARED on StereoAnything depth of the left view instead;
    # to follow it, set a learned stereo model (stages.stereo_depth.params.backend: torchscript) and
    # `depth_source: stereo`. auto keeps the dataset's structured-light GT over the depth of SGBM, the classical
    # stereo default.
    depth_source: auto
