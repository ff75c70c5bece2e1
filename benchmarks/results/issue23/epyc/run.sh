#!/usr/bin/env bash
# Issue 23 before/after, rerun on an idle AMD EPYC VM (2026-12-24): the four hot-path
# benchmarks of ../README (issue23_before_after.md), each tree running its own scripts
# from a git worktree, variants alternated per round (B A / A B), one thing at a time.
#   BEFORE=/path/to/worktree-at-f233f39 AFTER=/path/to/worktree-at-main bash run.sh 1 2
set -euo pipefail
OUT="${OUT:-$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)}"  # where results go
PY="${PY:-python}"
log() { echo "$(date -u +%FT%T) $* load $(cut -d' ' -f1-3 /proc/loadavg)" >> "$OUT/run_log.txt"; }
bench() {  # variant tree name round
    local variant=$1 tree=$2 name=$3 round=$4 args=()
    case $name in
        kan_bases) args=(--quick --threads 1 2) ;;
        kan_layer) args=(--quick --threads 1 2 --no-plot --methods 'floor Linear(9·in, out)'
                         'floor, warm buffers (out=, no autograd)' 'graphkan KANLinear') ;;
        propagation) args=(--quick --threads 1 2 --no-plot --methods 'graphkan auto'
                           'graphkan dense' 'graphkan sparse' 'dense P (precomputed)'
                           'torch.sparse CSR x2') ;;
        kan_orders) args=(--quick --threads 1 2) ;;
    esac
    log "start $variant $name r$round"
    (cd "$tree" && PYTHONPATH="$tree" "$PY" "benchmarks/$name.py" "${args[@]}" \
        --out-dir "$OUT" --name "${name}_issue23_${variant}_r${round}" \
        > "$OUT/${name}_issue23_${variant}_r${round}.log" 2>&1)
    log "end   $variant $name r$round rc $?"
}
for round in "$@"; do
    if (( round % 2 )); then order=(before after); else order=(after before); fi
    for name in kan_bases kan_layer propagation kan_orders; do
        for variant in "${order[@]}"; do
            tree=$BEFORE; [[ $variant == after ]] && tree=$AFTER
            bench "$variant" "$tree" "$name" "$round"
        done
    done
done
