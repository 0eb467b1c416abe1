# Sourced by the one-command GPU scripts beside it (base_asset.sh, experiment.sh), with OUT set:
# install.sh (the carried wheels, OUT/log.txt, versions; sets T0, start in s), then collects the 10
# task/config datasets of the shipped base (or of the experiment preset EXPERIMENT_PRESET's configs) (EPISODES demonstrations each, default 256 = the gpu preset's,
# seeds from 0) in parallel processes. A dataset already complete on a warm machine (meta.json with
# EPISODES attempted) is kept, so a second call goes straight to training.
source "$(dirname "${BASH_SOURCE[0]}")/install.sh"  # wheels, PYTHONPATH, log, versions (sets T0)
EPISODES=${EPISODES:-256}
# the task configs: the experiment preset's (EXPERIMENT_PRESET, which experiment.sh sets: gpu_geometry has a
# probe config in Randomized's place), else the suite's
if [ -n "${EXPERIMENT_PRESET:-}" ]; then
  # the last line: importing mujoco.mjx prints its missing-warp notes to stdout first
  CONFIGS=$(python3 -c "from benchmarks.run.experiment import PRESETS
print(*PRESETS['$EXPERIMENT_PRESET'][1].data.configs)" | tail -n 1; exit "${PIPESTATUS[0]}") \
    || { echo "no experiment preset $EXPERIMENT_PRESET"; exit 1; }
fi
CONFIGS=${CONFIGS:-clean randomized}
echo "configs: $CONFIGS"
pids=()
for t in touch_top place_relative stack_on rank_by_size handover; do
  for c in $CONFIGS; do
    d=data/suite/$t/$c
    python3 -c "import json,sys; sys.exit(json.load(open('$d/meta.json'))['n_attempted'] < $EPISODES)" 2>/dev/null && continue
    XLA_PYTHON_CLIENT_MEM_FRACTION=0.06 python3 -m benchmarks.data.collect --task $t --config $c \
      --episodes $EPISODES --batch 64 --out $d > "/tmp/collect_${t}_${c}.log" 2>&1 &
    pids+=($!)
  done
done
# the collectors' pids, not a bare wait: that also waits for install.sh's tee (bash >= 5.1), forever
[ ${#pids[@]} -gt 0 ] && wait "${pids[@]}"
echo "collect wall $(( $(date +%s) - T0 )) s: $(ls data/suite/*/*/meta.json | wc -l) datasets"
