#!/bin/bash
# The MinAtar grid behind results/minatar (issue 54): adam, trac and the frozen policy at seeds 1-8, and Adam at lr 3e-4
# and 1e-4 at seeds 1-5, at the script's defaults (10 tasks of 500k steps). One sweep.py call per run, two at a time
# with one torch thread each, seeds outermost, so that every method's seed k is in before seed k + 1. Run from the
# repo root after the README's install; rerunning it skips the completed runs and resumes interrupted ones (the runs
# committed in results/minatar count as completed). About 20 minutes a run, 34 runs: 6 hours of this 2-core machine.
# Ctrl-C stops it (each run checkpoints). Then: .venv/bin/python experiments/collect.py <out> results/minatar.
set -u
cd "$(dirname "$0")/.."
OUT="${OUT:-results/minatar}"
queue() {
    for seed in 1 2 3 4 5 6 7 8; do
        for method in adam trac frozen; do echo "$method - $seed"; done
        if [ "$seed" -le 5 ]; then echo "adam_lr 0.0003 $seed"; echo "adam_lr 0.0001 $seed"; fi
    done
}
one() {
    method=$1 lr=$2 seed=$3
    set -- --script ppo_minatar_lifelong.py --envs minatar5 --methods "$method" --seeds "$seed" --workers 1 --out "$OUT"
    [ "$lr" != "-" ] && set -- "$@" --learning-rate "$lr"
    .venv/bin/python experiments/sweep.py "$@" 2>&1 | tail -n 3
}
export -f one
export OUT
queue | xargs -P 2 -L 1 bash -c 'one "$0" "$1" "$2"'
