#!/usr/bin/env bash
# Build a labelkit benchmark as Slurm job arrays: one array task per shard and stage,
# each stage's array starting once the previous one has finished, then one aggregate.
#
#   CONFIG=configs/ordermind-sim.toml OUT=/scratch/ordermind bash scripts/slurm-array.sh
#
# Every stage shares generate's shard indices, so task $SLURM_ARRAY_TASK_ID of each
# stage reads the shard of the same index. Tasks that die are simply resubmitted:
# committed shards are skipped, interrupted ones redone (see `labelkit build`).
set -euo pipefail
: "${CONFIG:?set CONFIG=path/to/config.toml}"
: "${OUT:?set OUT=output folder}"
LABELKIT="${LABELKIT:-labelkit}"
PARTITION_ARGS="${PARTITION_ARGS:-}"       # e.g. "--partition=cpu --time=04:00:00"

# The plan gives the shard count (same for generate, annotate and label).
n=$("$LABELKIT" build "$CONFIG" --out "$OUT" --plan | awk '/^  shards/ {print $2}')
last=$((n - 1))
echo "submitting $n shards per stage from $CONFIG into $OUT"

submit() {  # submit NAME DEPENDENCY COMMAND...
  local name=$1 dep=$2
  shift 2
  sbatch --parsable $PARTITION_ARGS --job-name="labelkit-$name" --cpus-per-task=1 \
    ${dep:+--dependency=afterok:$dep} "$@"
}

gen=$(submit generate "" --array="0-$last" \
  --wrap="LP_NUM_THREADS=1 $LABELKIT generate $CONFIG --out $OUT/generate --shard \$SLURM_ARRAY_TASK_ID")
ann=$(submit annotate "$gen" --array="0-$last" \
  --wrap="$LABELKIT annotate $OUT/generate $CONFIG --out $OUT/annotate --shard \$SLURM_ARRAY_TASK_ID")
lab=$(submit label "$ann" --array="0-$last" \
  --wrap="$LABELKIT label $OUT/annotate $CONFIG --out $OUT/label --shard \$SLURM_ARRAY_TASK_ID")
# The last step is `build --stages aggregate`: it finds the stage folders above by their
# manifests' lineage, writes the benchmark and the card, and applies [build] options
# such as drop_generate_images (one copy of the images).
agg=$(submit aggregate "$lab" --cpus-per-task=4 \
  --wrap="$LABELKIT build $CONFIG --out $OUT --stages aggregate --workers 4")
echo "jobs: generate $gen, annotate $ann, label $lab, aggregate $agg"
