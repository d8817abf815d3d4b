# `exp=demo160`: fine-tunes the shipped 80x64 demo weights (endo3r/assets/demo_tiny.pth) to the tiny model at
# 160x128 (configs/model/tiny160.yaml), for bench/memory_ablation.py at a resolution where the instrument's flow
# spans more of a token. The result is NOT shipped; export it with
#   python -m endo3r.export.checkpoint runs/synthetic/demo160/checkpoints/last.ckpt runs/synthetic/demo160/weights.pth
# By hand, prepare the shards first with the one line below (data.prepare_overrides, space-separated; kept equal to
# them by tests/training/test_training_configs.py)
#
# make prepare-data MIX=synthetic ARGS="datasets.synthetic.source.root=${ENDO3R_RAW:-data/raw}/synthetic_demo160 datasets.synthetic.source.generate.sequences=12 datasets.synthetic.source.generate.frames=48 stages.rectify.params.width=160 stages.rectify.params.height=128 stages.pack.params.clip_len=8 stages.pack.params.clip_step=2 stages.stereo_depth.params.sgbm.num_disparities=32"
#
# then `OMP_NUM_THREADS=1 python -m endo3r.training.train mix=synthetic exp=demo160` (one thread, as `make demo-weights`
# sets for exp=demo: on a shared 2-core machine torch's default of 2 threads ran over 10x slower).
#
# Why these values: the same supervision as exp=demo (synthetic GT depth and T_wc, L_conf alone; see demo.yaml).
# Every tensor of the network keeps its shape at 160x128 (RoPE positions), so init_ckpt loads all of it and only
# the finer grid has to be learnt: a fine-tuning lr (a tenth of demo's), a short warm-up, and max_steps set from the
# step rate measured here (see the comment at max_steps) to keep the fine-tune within ~15 min on one CPU core.
# Same raw clips as exp=demo (seeds 0..11, 48 frames, rendered at 320x256) in their own root, so the two caches
# never share a folder; `rectify` area-resizes them to 128x160 as the demo resizes its input. SGBM's disparity
# range doubles with the width (16 -> 32). Seeds >= 100 stay held out for the demo and the bench.
model: tiny160
init_ckpt: endo3r/assets/demo_tiny.pth
seed: 0
trainer:
  # measured here: ~1.1 steps/s on one shared CPU core (OMP_NUM_THREADS=1) (4x the tokens of exp=demo's 1.8 steps/s at 80x64), so
  # 600 steps are ~9 min plus two validations; the loss is flat well before that (train/loss in
  # runs/synthetic/demo160/logs/version_N/metrics.csv)
  max_steps: 600
  accelerator: cpu
  devices: 1
  gradient_clip_val: 1.0
  log_every_n_steps: 25
  val_check_interval: 300
  checkpoint_every_n_steps: 200
  enable_progress_bar: false
optim:
  lr: 3.0e-4
  min_lr: 3.0e-6
  warmup_steps: 20
  weight_decay: 0.05
loss:
  weights: {flow: 0.0, depth: 0.0, conf: 1.0}
  options: {conf_both_branches: false}  # as bench/results/memory_ablation_160.json was trained
data:
  reverse_prob: 0.0               # no clip reversal: as bench/results/memory_ablation_160.json was trained
  batch_size: 2
  num_workers: 0
  samples_per_epoch: 400
  shuffle_buffer: 64
  val_sequences: 1
  val_batches: 4
  prepare_overrides:
    - datasets.synthetic.source.root=${oc.env:ENDO3R_RAW,data/raw}/synthetic_demo160
    - datasets.synthetic.source.generate.sequences=12
    - datasets.synthetic.source.generate.frames=48
    - stages.rectify.params.width=160
    - stages.rectify.params.height=128
    - stages.pack.params.clip_len=8
    - stages.pack.params.clip_step=2
    - stages.stereo_depth.params.sgbm.num_disparities=32
