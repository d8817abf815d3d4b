# `exp=demo`: trains the tiny model from random init into the weights `make demo` ships (endo3r/assets/demo_tiny.pth).
# Whole recipe: `python -m endo3r.demo_train` (prepare, train, export), about 10 minutes on one CPU core (prepare
# 2-3 min, 800 steps at ~1.8 steps/s). By hand, prepare the shards first with the one line below (data.prepare_overrides,
# space-separated; kept equal to them by tests/training/test_training_configs.py)
#
# make prepare-data MIX=synthetic ARGS="datasets.synthetic.source.root=${ENDO3R_RAW:-data/raw}/synthetic_demo datasets.synthetic.source.generate.sequences=12 datasets.synthetic.source.generate.frames=48 stages.rectify.params.width=80 stages.rectify.params.height=64 stages.pack.params.clip_len=8 stages.pack.params.clip_step=2 stages.stereo_depth.params.sgbm.num_disparities=16"
#
# then `python -m endo3r.training.train mix=synthetic exp=demo`.
#
# Why these values: the synthetic mix has exact GT depth and T_wc, so L_conf alone supervises the pointmaps fully;
# from random init L_Dflow counts only the pixels whose pointmaps happen to lie in front of the camera (few or none,
# depending on the init; train/flow/n logs them) and L_dep (stereo pseudo-depth) reaches
# only frame 0 there (the fitted cameras of later frames see their points behind them) and otherwise repeats what
# L_conf already sees, at the cost of two unrolled camera fits per frame, so both are off. A tiny
# network trained from scratch needs a far larger lr than Spann3R's fine-tuning value (5e-5).
# The clips are rendered at the demo's 320x256 and area-resized to 64x80 by `rectify`, as the demo resizes its
# input, so the network sees the same image statistics in training and in the demo. Seeds 0..11 are training
# data; the demo and its test use held-out seeds (>= 100).
model: tiny
seed: 0
trainer:
  max_steps: 800
  accelerator: cpu
  devices: 1
  gradient_clip_val: 1.0
  log_every_n_steps: 25
  val_check_interval: 400
  checkpoint_every_n_steps: 200
  enable_progress_bar: false
optim:
  lr: 1.0e-3
  min_lr: 1.0e-5
  warmup_steps: 50
  weight_decay: 0.05
loss:
  weights: {flow: 0.0, depth: 0.0, conf: 1.0}
  # the shipped weights were trained on the reference branch alone (before both-branch L_conf became the default)
  options: {conf_both_branches: false}
data:
  reverse_prob: 0.0               # no clip reversal: as the shipped demo weights were trained
  batch_size: 2
  num_workers: 0
  samples_per_epoch: 400
  shuffle_buffer: 64
  val_sequences: 1
  val_batches: 4
  prepare_overrides:
    - datasets.synthetic.source.root=${oc.env:ENDO3R_RAW,data/raw}/synthetic_demo
    - datasets.synthetic.source.generate.sequences=12
    - datasets.synthetic.source.generate.frames=48
    - stages.rectify.params.width=80
    - stages.rectify.params.height=64
    - stages.pack.params.clip_len=8
    - stages.pack.params.clip_step=2
    - stages.stereo_depth.params.sgbm.num_disparities=16
