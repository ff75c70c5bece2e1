#!/usr/bin/env bash
# Issue 23 before/after with the dense kernel product (2026-12-24, idle AMD EPYC): the four
# hot-path benchmarks by ../epyc/run.sh (same arguments, rounds alternated), results here,
# then the in-process micro-timings.
#   BEFORE=/path/to/worktree-at-f233f39 AFTER=/path/to/worktree-at-main bash run.sh 1 2 3 4
set -euo pipefail
OUT="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
PY="${PY:-python}"
OUT="$OUT" PY="$PY" bash "$OUT/../epyc/run.sh" "$@"
# The in-process micro-timings of the skeleton (../epyc/*_micro.py), alternated.
MICRO="$OUT/../epyc"
for round in 1 2 3; do
    if (( round % 2 )); then order=(before after); else order=(after before); fi
    for variant in "${order[@]}"; do
        tree=$BEFORE; [[ $variant == after ]] && tree=$AFTER
        for args in "propagation_micro.py 64" "propagation_micro.py 1024" \
                    "graph_kan_conv_micro.py 64 240"; do
            read -r script rest <<< "$args"
            # shellcheck disable=SC2086 # rest: the script's arguments, split on purpose
            echo "$variant r$round $args: $(cd "$tree" && PYTHONPATH="$tree" "$PY" \
                "$MICRO/$script" $rest)" >> "$OUT/micro.txt"
        done
    done
done
