# Stage `video_depth` (stages/video_depth.py): affine-invariant inverse-depth pseudo-labels for L_dep.
# The paper's labels come from Video Depth Anything, not the default: it is not on PyPI and pins torch 2.1.1. To use
# it, put its repo on PYTHONPATH and set here backend: video_depth_anything and video_depth_anything.weights:
# weights/video_depth_anything_vits.pth (here, not on the command line, which would override the GT datasets'
# backend: none too; stages/video_depth.py).
params:
  backend: depth_anything_v2   # none | stereo | depth_anything_v2 | video_depth_anything
  depth_anything_v2:
    model: ${oc.env:ENDO3R_WEIGHTS,weights}/Depth-Anything-V2-Small-hf   # a save_pretrained folder
    input_size: 518
    align_window: 4            # least-squares scale/shift alignment across overlapping windows
  video_depth_anything:
    weights: ""                # video_depth_anything_vits.pth (needs its package on PYTHONPATH)
runtime:
  device: cpu
  batch_size: 4                # frames per network batch and per upstream read (memory is bounded by it, not by T)
