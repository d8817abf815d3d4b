# `make train EXP=debug`: the tiny model on a tiny synthetic mix, a few CPU steps. Prepare its shards first with the
# one line below (data.prepare_overrides, space-separated; the raw root follows ENDO3R_RAW as the overrides do, and
# tests/training/test_training_configs.py keeps the two equal; a run without the shards prints it, paths resolved):
#
# make prepare-data MIX=synthetic ARGS="datasets.synthetic.source.root=${ENDO3R_RAW:-data/raw}/synthetic_debug datasets.synthetic.source.generate.frames=12 datasets.synthetic.source.generate.width=80 datasets.synthetic.source.generate.height=64 stages.rectify.params.width=80 stages.rectify.params.height=64 stages.pack.params.clip_len=4 stages.stereo_depth.params.sgbm.num_disparities=16"
#
model: tiny
trainer:
  max_steps: 20
  accelerator: cpu
  devices: 1
  log_every_n_steps: 5
  val_check_interval: 10
  checkpoint_every_n_steps: 10
optim:
  warmup_steps: 5
data:
  reverse_prob: 0.0               # no clip reversal: keeps the debug run's recorded numbers
  batch_size: 2
  num_workers: 0
  samples_per_epoch: 20
  shuffle_buffer: 8
  val_batches: 2
  prepare_overrides:
    - datasets.synthetic.source.root=${oc.env:ENDO3R_RAW,data/raw}/synthetic_debug
    - datasets.synthetic.source.generate.frames=12
    - datasets.synthetic.source.generate.width=80
    - datasets.synthetic.source.generate.height=64
    - stages.rectify.params.width=80
    - stages.rectify.params.height=64
    - stages.pack.params.clip_len=4
    - stages.stereo_depth.params.sgbm.num_disparities=16
