# Sourced by the GPU chain scripts (run from the repository root on the device): once per machine, joins the four
# carried parts of the Warp/Newton bundle (/tmp/p/part00..02 and .gpu-e4/part03), checks it against .gpu-e4/bundle.sha, unpacks it and the
# other wheels of .gpu-e4 into /tmp/site and copies the package to /tmp/pkg (kernels and scenes inside it, as installed);
# every call then writes the machine's GPU, CPU and package versions to $OUT/machine.txt.
export PYTHONUNBUFFERED=1 PYTHONPATH=/tmp/pkg:/tmp/site
if [ ! -f /tmp/setup.done ]; then
  cp .gpu-e4/part0* /tmp/p/ && (cd /tmp/p && cat part0* > bundle.tar)   # the parts in order
  sha256sum /tmp/p/bundle.tar | tee $OUT/bundle_sha.txt
  grep -q "$(cat .gpu-e4/bundle.sha)" $OUT/bundle_sha.txt || { echo "bundle checksum mismatch"; exit 3; }
  mkdir -p /tmp/b /tmp/site && tar xf /tmp/p/bundle.tar -C /tmp/b
  for w in /tmp/b/*.whl .gpu-e4/*.whl; do python -m zipfile -e "$w" /tmp/site; done
  mkdir -p /tmp/pkg && cp -r smdjax /tmp/pkg/ && cp -r kernels /tmp/pkg/smdjax/kernels && cp -r scenes /tmp/pkg/smdjax/scenes
  touch /tmp/setup.done
fi
{ nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv; lscpu | grep -E "Model name|^CPU\(s\)|Flags" | cut -c1-300
  python -c "import sys, jax, warp, newton, flax; print(sys.version.split()[0], 'jax', jax.__version__, 'warp', warp.__version__, 'newton', newton.__version__, 'flax', flax.__version__, jax.devices())"; } > $OUT/machine.txt 2>&1
