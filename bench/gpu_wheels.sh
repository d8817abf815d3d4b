#!/usr/bin/env bash
# Download (here, where the package registries are reachable) the wheels bench/gpu.sh needs on the GPU machine,
# whose image has Python 3.12 with torch, torchvision, Lightning, OpenCV, numpy, h5py, tifffile, tqdm and PyYAML but
# no pycolmap, omegaconf or webdataset (bench/train_step.py reads the pack shards) and no network. They land in .whl/ (git-ignored); the device call carries it: carry [".whl"].
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-python3}
mkdir -p .whl
platforms=()
for p in manylinux_2_28_x86_64 manylinux_2_27_x86_64 manylinux_2_17_x86_64 manylinux2014_x86_64 manylinux1_x86_64; do
  platforms+=(--platform "$p")
done
"$PY" -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp "${platforms[@]}" \
  -d .whl pycolmap==4.2.1 omegaconf==2.4.0 webdataset==1.0.2 braceexpand==0.1.7
ls -l .whl
echo "wheels in $(pwd)/.whl ($(du -sh .whl | cut -f1)); the device call carries them: carry [\".whl\"]"
