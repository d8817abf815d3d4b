# `exp=selfsup_demo`: GT-free fine-tuning of the demo's tiny weights (endo3r/assets/demo_tiny.pth) with L_Dflow + L_dep
# only, as the paper fine-tunes on surgical video without ground truth. Run and score it with `python bench/selfsup_demo.py`
# (renders unseen clips, prepares them, fine-tunes, scores held-out clips before/after; bench/results/selfsup_demo.json).
# By hand, once bench/selfsup_demo.py has rendered the raw clips (`generate` is off), prepare the shards with the one
# line below (data.prepare_overrides, space-separated; kept equal to them by tests/training/test_training_configs.py)
#
# make prepare-data MIX=synthetic ARGS="datasets.synthetic.source.root=${ENDO3R_RAW:-data/raw}/synthetic_selfsup datasets.synthetic.source.generate=null stages.rectify.params.width=80 stages.rectify.params.height=64 stages.pack.params.clip_len=8 stages.pack.params.clip_step=2 stages.stereo_depth.params.sgbm.num_disparities=16 stages.stereo_depth.params.scale=4"
#
# then `python -m endo3r.training.train mix=synthetic exp=selfsup_demo`.
#
# Why these values: L_conf is off (weight 0), so no GT depth or T_wc reaches the network; the labels are the pack
# stage's DIS optical flow (L_Dflow) and SGBM stereo pseudo-depth (L_dep, scale/shift invariant inverse depth), both
# computed from the images. The clips are rendered by bench/selfsup_demo.py from seeds 200.. (the demo weights saw
# 0..11, the demo scores seeds >= 100) into their own raw root with `generate` off, so the files are exactly the
# rendered ones. lr 1e-4 (10x below the from-scratch demo recipe) because this starts from trained weights; a short
# warmup keeps the first steps, whose Adam moments are empty, from jolting them. Same 80x64 rectify as the demo.
# Stereo is matched at 4x (the raw 320x256 pair, rectified onto the 80x64 rays) and reduced to 80x64: on these clips
# SGBM AbsRel 0.189 -> 0.041 against matching the 80x64 pair (bench/results/stereo_scale.json, 80x64_from_320x256).
model: tiny
init_ckpt: endo3r/assets/demo_tiny.pth
seed: 0
trainer:
  max_steps: 100
  accelerator: cpu
  devices: 1
  gradient_clip_val: 1.0
  log_every_n_steps: 10
  val_check_interval: 100
  checkpoint_every_n_steps: 50
  enable_progress_bar: false
optim:
  lr: 1.0e-4
  min_lr: 1.0e-5
  warmup_steps: 10
  weight_decay: 0.05
loss:
  weights: {flow: 1.0, depth: 1.0, conf: 0.0}
data:
  reverse_prob: 0.0               # no clip reversal: as bench/results/selfsup_demo.json was recorded
  batch_size: 2
  num_workers: 0
  samples_per_epoch: 400
  shuffle_buffer: 64
  val_sequences: 1
  val_batches: 2
  prepare_overrides:
    - datasets.synthetic.source.root=${oc.env:ENDO3R_RAW,data/raw}/synthetic_selfsup
    - datasets.synthetic.source.generate=null
    - stages.rectify.params.width=80
    - stages.rectify.params.height=64
    - stages.pack.params.clip_len=8
    - stages.pack.params.clip_step=2
    - stages.stereo_depth.params.sgbm.num_disparities=16
    - stages.stereo_depth.params.scale=4
