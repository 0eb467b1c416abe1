# Sourced by the one-command GPU scripts beside it (base_asset.sh, experiment.sh), with OUT set:
# installs the carried wheels, logs to OUT/log.txt, and collects the 10 task/config datasets of the
# shipped base (EPISODES demonstrations each, default 256 = the gpu preset's, seeds from 0) in parallel processes; sets T0 (start, s).
# A dataset already complete on a warm machine (meta.json with EPISODES attempted) is kept, so a second
# call goes straight to training.
python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site .whl/*.whl || exit 1
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1
exec > >(tee "$OUT/log.txt") 2>&1
python3 -c "import jax, flax, optax, mujoco; print(jax.__version__, flax.__version__, optax.__version__, mujoco.__version__, jax.devices())"
nvidia-smi --query-gpu=name,memory.total --format=csv
T0=$(date +%s)
EPISODES=${EPISODES:-256}
for t in touch_top place_relative stack_on rank_by_size handover; do
  for c in clean randomized; do
    d=data/suite/$t/$c
    python3 -c "import json,sys; sys.exit(json.load(open('$d/meta.json'))['n_attempted'] < $EPISODES)" 2>/dev/null && continue
    XLA_PYTHON_CLIENT_MEM_FRACTION=0.06 python3 -m benchmarks.collect --task $t --config $c \
      --episodes $EPISODES --batch 64 --out $d > "/tmp/collect_${t}_${c}.log" 2>&1 &
  done
done
wait
echo "collect wall $(( $(date +%s) - T0 )) s: $(ls data/suite/*/*/meta.json | wc -l) datasets"
