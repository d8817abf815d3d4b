# `exp=finetune_videos`: self-supervised fine-tuning (L_Dflow + L_dep, no L_conf: there is no GT) of a trained Endo3R
# on your own monocular surgical videos, the `videos` mix (configs/datasets/videos.yaml: every video under
# ${ENDO3R_RAW:-data/raw}/videos, any sub-folders). Steps:
#
#   make check-data MIX=videos                   # lists every video found, and any that cannot be decoded
#   make prepare-data MIX=videos                 # rectify, DIS flow, Depth Anything V2 pseudo-depth, pack
#   make train MIX=videos EXP=finetune_videos ARGS="init_ckpt=/path/to/endo3r.pth"   # rerun to resume
#   make reconstruct ARGS="input=my_video.mp4 ckpt=runs/videos/finetune_videos/checkpoints/last.ckpt out=outputs/mine"
#
# Pass to `make train` (as `data.prepare_overrides=[...]`) any key=value you gave `make prepare-data`, so the shard
# keys match. init_ckpt defaults to weights/endo3r.pth (ENDO3R_WEIGHTS): the released checkpoint put where the other
# learned weights go. It must name a trained checkpoint: a missing file stops the run naming it, and training from
# random weights is pointless here, since the flow term sees only the pixels whose untrained pointmaps happen to lie
# in front of the camera, few or none depending on the init (README, "Initialise from ..."). `model` must match the
# checkpoint (full = the released Endo3R).
#
# Why these values: loss weights are default.yaml's flow : depth ratio (0.1 : 1; L_Dflow is an L1 in pixels at
# 320x256, so it would dominate at 1 : 1) with conf 0. lr 5e-6, a tenth of default.yaml's 5e-5 (itself Spann3R's
# fine-tuning value), because this adapts trained weights to GT-free video only (as selfsup_demo.yaml is 10x below its from-scratch recipe: at lr 1e-4 its GT-free steps raised
# depth AbsRel 0.038 -> 0.057, at 1e-5 only to 0.041, bench/results/selfsup_demo.json); a short warmup keeps the first
# steps, whose Adam moments are empty, from jolting the weights. Validation holds the last video out
# (data.val_sequences; with a single video set data.val_sequences=0).
mix: videos
model: full
init_ckpt: ${oc.env:ENDO3R_WEIGHTS,weights}/endo3r.pth
trainer:
  max_steps: 5000
  log_every_n_steps: 50
  val_check_interval: 500
  checkpoint_every_n_steps: 500
optim:
  lr: 5.0e-6
  min_lr: 5.0e-7
  warmup_steps: 100
loss:
  weights: {flow: 0.1, depth: 1.0, conf: 0.0}
