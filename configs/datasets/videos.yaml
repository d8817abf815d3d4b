# Your own monocular surgical videos (no calibration, no GT): every video under the root, any depth of sub-folders.
# Sequence id = the path under the root without its suffix (a/case1.mp4 -> a_case1), so same-named files in
# different folders stay apart. `make check-data MIX=videos` lists what it finds before a long prepare.
name: videos
source:
  adapter: videos
  root: ${oc.env:ENDO3R_RAW,data/raw}/videos
  options: {}            # endo3r.data.videos.Options: video_globs (default **/*.{mp4,avi,mov,mkv,mpg}), exclude_globs,
                         # ignore_case, stride (e.g. 2: 12.5 fps of 25 fps video), count_slack
stages: [rectify, optical_flow, video_depth, pack]   # monocular: rectify = centre-crop + resize
params:
  video_depth:           # L_dep's pseudo-depth; Depth Anything V2 needs its model folder (never downloaded):
    backend: depth_anything_v2   # huggingface-cli download depth-anything/Depth-Anything-V2-Small-hf --local-dir
                                 # weights/Depth-Anything-V2-Small-hf (or set depth_anything_v2.model=<dir>);
                                 # `backend=video_depth_anything` with its checkpoint, or `backend=none` to train
                                 # on the flow loss alone (it does not constrain depth: not recommended)
  pack:
    supervision: {conf: false, metric: false}   # no GT depth or T_wc: L_conf never applies, nothing is in mm
