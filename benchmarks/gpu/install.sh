# Sourced (with OUT set) by every one-command GPU script: setup.sh (then base_asset.sh, experiment.sh) and
# benchmarks/perf/gpu_suite.sh. Installs the carried wheels (.whl/: mujoco, tyro, gymnasium, augmax, einops,
# ... that the GPU image lacks) into /tmp/site, puts it and the repo on PYTHONPATH, logs everything to
# OUT/log.txt, prints the versions and the GPU; sets T0 (start, s). NO_WHEELS=1 skips the install and PY picks the
# interpreter (default python3): the CPU dry run of gpu_suite.sh uses the project's venv.
PY=${PY:-python3}
if [ "${NO_WHEELS:-0}" != 1 ]; then
  "$PY" -m pip install -q --no-index --no-deps --no-compile --target /tmp/site .whl/*.whl || exit 1
fi
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1
exec > >(tee "$OUT/log.txt") 2>&1
"$PY" -c "import jax, flax, optax, mujoco; print(jax.__version__, flax.__version__, optax.__version__, mujoco.__version__, jax.devices())"
nvidia-smi --query-gpu=name,memory.total --format=csv || echo "nvidia-smi: not found (no GPU)"
T0=$(date +%s)
