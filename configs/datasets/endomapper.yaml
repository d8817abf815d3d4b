name: endomapper
source:
  adapter: endomapper
  root: ${oc.env:ENDO3R_RAW,data/raw}/endomapper
  options: {}            # endo3r.data.endomapper.Options: sequence_glob, model_dir, image_dir, scale_to_mm, min_segment_frames, frame_step, sequences
stages: [rectify, optical_flow, video_depth, pack]   # monocular: rectify = centre-crop + resize
params:                # per-dataset stage params (override configs/stages/*.yaml)
  pack:
    supervision: {metric: false}     # COLMAP poses have an arbitrary scale and no depth
    # so no L_conf (it needs depth): Endomapper trains on L_Dflow and L_dep only; its poses feed no loss
