#!/bin/bash
# Prepare the carries of docs/gpu_runs/run_gpu_cells.sh and run_gpu_eval.sh (run in the repository root, with the
# project's venv at .venv; the pip index must be reachable). The lent machine has Python 3.12, jax, flax, optax,
# orbax-checkpoint, scipy, matplotlib, imageio and tqdm (docs of the device tool); this carries the rest:
#   .gpu-e1..e3: Warp 1.19.0 (without warp/examples; warp-clang.so stays: Newton's ModelBuilder runs CPU kernels
#                while it finalises a cloth) and Newton 1.8.0 as one tar split into parts part00..part02 of 45 MB
#                (each call's working tree, about 17 MB, plus one part stays under the 64 MiB a call carries);
#   .gpu-e4:     the last part (part03), bundle.sha and the other wheels for Python 3.12 (MuJoCo and MJX, trimesh,
#                Hydra and OmegaConf); docs/gpu_runs/gpu_setup.sh copies its part next to the others.
# Then, in calls in quick succession (the machine stays warm 30 s between calls):
#   carry [".gpu-e1"]: mkdir -p /tmp/p && cp .gpu-e1/part0* /tmp/p/      (then .gpu-e2 and .gpu-e3 the same way)
#   carry [".gpu-e4"]: CELLS="method:task ..." bash docs/gpu_runs/run_gpu_cells.sh
set -e
W=$(mktemp -d)
.venv/bin/python -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
  --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64 \
  --platform manylinux2014_x86_64 -d $W warp-lang==1.19.0 newton==1.8.0 mujoco==4.0.1 mujoco-core==4.0.1 \
  mujoco-mjx==3.17.0 trimesh==5.2.5 hydra-core==1.3.8 omegaconf==2.3.1 glfw==2.11.1 PyOpenGL==4.0.0
.venv/bin/python -m pip wheel -q --no-deps -w $W antlr4-python3-runtime==4.9.3   # an sdist on PyPI: built here
T=$(mktemp -d)
cp $W/warp_lang-1.19.0-*.whl $W/newton-1.8.0-*.whl $T/ && zip -q -d $T/warp_lang-1.19.0-*.whl 'warp/examples/*'
tar cf $T.tar -C $T . && split -b 45M -d $T.tar $T.part
test "$(ls $T.part* | wc -l)" -eq 4 || { echo "the bundle no longer splits into four parts"; exit 2; }
grep -qx '/.gpu-\*/' .git/info/exclude 2>/dev/null || echo '/.gpu-*/' >> .git/info/exclude
for i in 1 2 3 4; do rm -rf .gpu-e$i && mkdir .gpu-e$i; done
for i in 0 1 2 3; do mv $T.part0$i .gpu-e$((i + 1))/part0$i; done
sha256sum $T.tar | cut -d' ' -f1 > .gpu-e4/bundle.sha
cp $W/mujoco*.whl $W/trimesh*.whl $W/hydra*.whl $W/omegaconf*.whl $W/antlr4*.whl $W/glfw*.whl $W/pyopengl*.whl .gpu-e4/
rm -rf $W $T $T.tar
du -sh .gpu-e1 .gpu-e2 .gpu-e3 .gpu-e4
