#!/bin/bash
# Prepare the carries of the batched-simulation GPU chain (run in /work/main; WT = the worktree with the code).
#   Warp 1.19.0 (without warp/examples; warp-clang.so stays: Newton's ModelBuilder runs CPU kernels while it
#   finalises a cloth) and Newton 1.8.0 for Python 3.12, one tar split into parts of at most 50 MB, one
#   part per carried folder .gpu-batch1, .gpu-batch2, ...; the last folder also gets the code and run_gpu_batch.sh.
set -e
W=${WHEELS:-/tmp/whl_warp}
WT=${WT:-/work/wt-batch}
T=$(mktemp -d)
cp $W/warp_lang-1.19.0-*.whl $T/ && zip -q -d $T/warp_lang-1.19.0-*.whl 'warp/examples/*'
cp $W/newton-1.8.0-*.whl $T/
tar cf $T.tar -C $T . && sha256sum $T.tar | cut -d' ' -f1 > $T.sha
split -b 50M -d $T.tar $T.part
n=$(ls $T.part* | wc -l)
rm -rf .gpu-batch*
for i in $(seq 1 $n); do mkdir .gpu-batch$i; mv $T.part0$((i - 1)) .gpu-batch$i/part0$((i - 1)); done
last=.gpu-batch$n
cp $T.sha $last/bundle.sha && cp $WT/docs/gpu_runs/run_gpu_batch.sh $last/
cp -r $WT/smdjax $WT/kernels $WT/scenes $WT/experiments $last/ && find $last -name __pycache__ -prune -exec rm -rf {} +
du -sh .gpu-batch*
# Then one device call per folder, in quick succession (the machine stays warm 30 s between calls):
#   carry [".gpu-batch1"]: mkdir -p /tmp/p && cp .gpu-batch1/part00 /tmp/p/      (and so on for the middle ones)
#   carry [".gpu-batchN"]: cd .gpu-batchN && bash run_gpu_batch.sh
