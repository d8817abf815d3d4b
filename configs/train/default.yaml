# Training: `python -m endo3r.training.train mix=<mix> exp=<exp> [key=value ...]` (or `make train MIX=... EXP=...`).
# Layers: this file < configs/train/<exp>.yaml (when it exists) < the command line. Schema: endo3r/training/train.py.
mix: synthetic                    # configs/mixes/<mix>.yaml (datasets, weights, clip length); shards from its pack stage
model: full                       # configs/model/<model>.yaml
exp: default                      # run name and the overlay configs/train/<exp>.yaml (a name without one: warned)
run_dir: runs/${mix}/${exp}       # fixed: rerunning the same command resumes from its newest checkpoint (by step)
init_ckpt: null                   # DUSt3R / MonST3R / Spann3R / Endo3R file for a fresh run (the paper does not say
                                  # which; its ablation baseline is MonST3R's numbers; null = random weights, warned
                                  # for a ViT-L; must fit `model`)
cache_root: ${oc.env:ENDO3R_CACHE,cache}   # same default as configs/prepare.yaml
configs_dir: ""                   # "" = this repository's configs/ (used to recompute the pack cache keys)
seed: 0
model_overrides: []               # e.g. [mem_dropout=0.1]

trainer:
  max_steps: 100000               # > 0: the run and the cosine schedule end here
  precision: 32-true              # bf16-mixed on GPUs that have it (Spann3R trains without AMP); a non-finite
                                  # gradient stops the run, except under 16-mixed where the GradScaler skips it
  accelerator: auto
  devices: auto
  num_nodes: 1
  strategy: auto                  # ddp on several GPUs / nodes (each rank and worker draws its own seeded stream)
  accumulate_grad_batches: 1
  gradient_clip_val: 1.0          # Spann3R
  log_every_n_steps: 50
  val_check_interval: 2000        # training batches between validations
  num_sanity_val_steps: 0
  checkpoint_every_n_steps: 1000
  enable_progress_bar: true

optim:                            # Spann3R: AdamW (0.9, 0.95), wd 0.05 (none on biases / norms), lr 5e-5 -> 1e-6
  lr: 5.0e-5
  min_lr: 1.0e-6
  weight_decay: 0.05
  betas: [0.9, 0.95]
  warmup_steps: 1000

loss:                             # L = l1 L_Dflow + l2 L_dep + l3 L_conf (weights not published; see endo3r/losses/criterion.py)
  weights: {flow: 0.1, depth: 1.0, conf: 1.0}
  options: {}                     # endo3r.losses.LossOptions fields (alpha, metric_scale, ...)

data:
  batch_size: 2                   # clips per device
  num_workers: 4
  samples_per_epoch: 10000        # per device; an epoch only bounds the data pipeline (training stops at max_steps)
  shuffle_buffer: 64
  seed: 0
  val_sequences: 1                # last sequence of each dataset held out for validation (0 = none)
  max_bad_shards: 0               # corrupt shards to skip with a warning (per worker); 0 = stop at the first
  val_batches: 4
  prepare_overrides: []           # the same key=value overrides `make prepare-data` was given (so the keys match)
  log_samples: false              # per-rank clip ids of every batch -> run_dir/samples/rank<r>.jsonl
  reverse_prob: 0.5               # p(clip played backwards): Spann3R's frame sampling, kept by the released Endo3R code
