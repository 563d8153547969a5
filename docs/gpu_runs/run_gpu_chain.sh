#!/bin/bash
# Last call of the chain: assemble the wheel bundle carried in four parts, install, benchmark.
REPO=$(pwd)
set -o pipefail
cp .whlw4/part03 /tmp/p/ && cd /tmp/p && cat part00 part01 part02 part03 > bundle.tar && sha256sum bundle.tar | tee $OUT/bundle_sha.txt
grep -q "$(cat $REPO/.whlw4/bundle.sha)" $OUT/bundle_sha.txt || { echo "bundle checksum mismatch"; exit 3; }
mkdir -p b /tmp/site && tar xf bundle.tar -C b && for w in b/*.whl; do python -m zipfile -e "$w" /tmp/site; done
mkdir -p /tmp/pkg && cp -r $REPO/smdjax /tmp/pkg/ && cp -r $REPO/kernels /tmp/pkg/smdjax/kernels && cp -r $REPO/scenes /tmp/pkg/smdjax/scenes
export PYTHONPATH=/tmp/pkg:/tmp/site PYTHONUNBUFFERED=1
cd $REPO
nvidia-smi --query-gpu=name,memory.total,driver_version,clocks.sm,clocks.mem --format=csv | tee $OUT/gpu.txt
python -c "import warp as wp, newton, mujoco, jax; wp.init(); print('warp', wp.__version__, wp.get_cuda_devices(), 'newton', newton.__version__, 'mujoco', mujoco.__version__, 'jax', jax.__version__, jax.devices())" 2>&1 | tee -a $OUT/gpu.txt
timeout ${T1:-140} python experiments/bench_backends.py --backends newton,mjx:newton --batch 1,512,4096 --resolution 6 --frames 10 --repeats 2 --bandwidth --time-budget 60 --out $OUT/bench_gpu.json 2>&1 | grep -v "Warp\|^   " | tee $OUT/bench_gpu.log
timeout ${T2:-40} python experiments/bench_gpu_jax.py --parts optim --restarts 2,256 --iterations 2 --repeats 3 --out $OUT/optim_gpu.json 2>&1 | tee $OUT/optim_gpu.log
echo done
