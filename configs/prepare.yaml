# Data preparation: `python -m pipeline prepare mix=<name> [key=value ...]` (or `make prepare-data MIX=<name>`).
# Everything here is a runtime setting that never enters a cache key, except strict_code (what keys hold).
registry: stages            # Python module exposing STAGES and make_source (the engine knows nothing else)
cache_root: ${oc.env:ENDO3R_CACHE,cache}   # outputs land in <cache_root>/<dataset>/<stage>/<key16>/
mix: synthetic              # configs/mixes/<mix>.yaml decides which datasets are prepared
workers: 1                  # processes per stage (units run in parallel); 1 = in-process
progress: true              # progress bars on stderr; when stderr is not a terminal (a SLURM log, a pipe) every bar is
                            # plain lines instead, with no \r redraws or cursor moves: the engine's one per finished
                            # unit, the per-frame bars one every 30 s and a final one (pipeline/progress.py)
strict_code: false          # true: keys also hold the sha256 of each stage's source + StageSpec.code modules, so editing
                            # a backend without bumping the stage's version still reruns it (and all downstream)
