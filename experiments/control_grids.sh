#!/bin/bash
# Every Gym Control grid behind the README's results (issue 16, then issue 31's), in priority order, into
# results/control (the gravity shift into results/control-gravity, the held-out lr check into
# results/control-heldout, the diagnostics reruns into runs/control-diagnostics, MountainCar into
# results/control-mountaincar, issue 56's lr-1e-3 runs into results/control-cchain and its departures into
# results/control-departures: roots of their own, so the tables read from results/control keep their methods and
# Holm families). Run from the repo root after the README's install; rerunning it skips the
# completed runs and resumes interrupted ones, so it carries the grids across interruptions. Two runs
# at a time: about a day of this 2-core machine. Then: .venv/bin/python experiments/collect.py
# results/control results/control, and the same for the other roots (gzips the metrics for
# committing; the working files are ignored by git).
set -u
cd "$(dirname "$0")/.."
S=".venv/bin/python experiments/sweep.py --script ppo_control_lifelong.py --workers ${WORKERS:-2}"
ALL="--envs CartPole-v1,LunarLander-v3,Acrobot-v1"
OUT="--out results/control"
$S $ALL $OUT --methods adam,trac,mechanic,crelu,layernorm,reset --seeds 1-5
$S $ALL $OUT --methods trac,mechanic --seeds 6-10
$S $ALL $OUT --methods trac_layernorm,plasticity,warmstart --seeds 1-5
$S --envs CartPole-v1 --out results/control-gravity --methods adam,trac --seeds 1-5 -- --shift gravity
# L2-init at the lambda that was best per env under the old value target (README, history at 0391a49)
$S --envs CartPole-v1 $OUT --methods l2init --l2-init-coef 0.001 --seeds 1-5
$S --envs LunarLander-v3 $OUT --methods l2init --l2-init-coef 50 --seeds 1-5
$S --envs Acrobot-v1 $OUT --methods l2init --l2-init-coef 0.01 --seeds 1-5
# The paper's AdamW weight-decay sweep, 2 seeds each; then each env's best weight decay at 5 seeds.
for wd in 0.0001 0.001 0.01 0.1 1 5 10 15 50; do
    $S $ALL $OUT --methods adamw --weight-decay $wd --seeds 1-2
done
.venv/bin/python experiments/aggregate.py results/control --best-setting adamw | while read -r env wd; do
    $S --envs "$env" $OUT --methods adamw --weight-decay "$wd" --seeds 1-5 < /dev/null
done
# Issue 31's grids, in its priority order (1, 3, 2, 4).
# (1) Plain Adam at two smaller learning rates than the paper's 0.01, 5 seeds each (runs: adam_lr-<lr>).
for lr in 0.001 0.003; do
    $S $ALL $OUT --methods adam_lr --learning-rate $lr --seeds 1-5
done
# (3) Mechanic storing its base iterate (mechanic-pytorch's store_delta=True), 10 seeds.
$S $ALL $OUT --methods mechanic_delta --seeds 1-10
# (1, extended) lr 1e-3 beat 3e-3 on every env and drew level with TRAC on LunarLander, 3e-4 beat 1e-3
# on CartPole and Acrobot, and 1e-4 and then 3e-5 beat the lr before them there again: on down until the
# trend turns (on CartPole at 1e-5, on Acrobot and LunarLander at 3e-6).
for lr in 0.0003 0.0001 0.00003 0.00001 0.000003; do
    $S $ALL $OUT --methods adam_lr --learning-rate $lr --seeds 1-5
done
# (2) The gravity shift with Adam at lr 1e-3 (CartPole's best of (1)'s first two lrs), then at CartPole's
# best lr of all of (1)'s (a rerun skips it when that is 1e-3 again).
GRAVITY="--envs CartPole-v1 --out results/control-gravity --methods adam_lr --seeds 1-5"
$S $GRAVITY --learning-rate 0.001 -- --shift gravity
.venv/bin/python experiments/aggregate.py results/control --best-setting adam_lr | grep '^CartPole-v1 ' |
    while read -r env lr; do $S $GRAVITY --learning-rate "$lr" -- --shift gravity < /dev/null; done
# (4) TRAC and default Mechanic from 10 to 20 seeds.
$S $ALL $OUT --methods trac,mechanic --seeds 11-20
# (1, held out) Adam's best lr per env was picked on the seeds it is scored on: score it again on fresh
# seeds 6-10, in a root of their own so that no table mixes them with the seeds that picked it.
.venv/bin/python experiments/aggregate.py results/control --best-setting adam_lr | while read -r env lr; do
    $S --envs "$env" --out results/control-heldout --methods adam_lr --learning-rate "$lr" --seeds 6-10 < /dev/null
done
# Is TRAC parameter-free, and does ours behave like the authors' TRAC? On the seeds TRAC already has, in
# priority order: (b) TRAC at base lr 1e-3 (the paper: "negligible differences" from 1e-2), seeds 1-10;
# (c) the authors' package (trac-optimizer 0.0.2) around the same Adam, seeds 1-10; (d) TRAC's tuner eps
# and beta grid, seeds 1-5; (e) the metric's floor, the initial policy never trained, seeds 1-5.
$S $ALL $OUT --methods trac_lr --learning-rate 0.001 --seeds 1-10
$S $ALL $OUT --methods trac_official --seeds 1-10
for eps in 0.0001 1e-12; do
    $S $ALL $OUT --methods trac_eps --trac-eps $eps --seeds 1-5
done
for betas in 0.9,0.99,0.999 0.9999,0.99999,0.999999; do
    $S $ALL $OUT --methods trac_betas --trac-betas $betas --seeds 1-5
done
$S $ALL $OUT --methods frozen --seeds 1-5
# The floor beside the other tables: the frozen policy under the gravity shift, and at the held-out
# table's seeds 6-10 (CartPole and LunarLander; on Acrobot seeds 1-5 score -399.7 ± 0.1 an update, the
# -400 floor, at 17-25 minutes a run).
$S --envs CartPole-v1 --out results/control-gravity --methods frozen --seeds 1-5 -- --shift gravity
$S --envs LunarLander-v3,CartPole-v1 $OUT --methods frozen --seeds 6-10
# (c, extended) At 10 seeds ours against the authors' package on LunarLander is unresolved (-85k
# [-239k, +69k], p 0.24), so seeds 11-20 there, as (c) plans; CartPole and Acrobot are level at 10.
$S --envs LunarLander-v3 $OUT --methods trac_official --seeds 11-20
# Issue 58 (2): adam and trac at seeds 1-5 again, now with the plasticity diagnostics in their rows, into a working
# root; `experiments/reference_runs.py --compare-grids results/control runs/control-diagnostics` checks every old
# field against the committed runs (a reproduction check). Where all are equal the rows may replace the committed ones
# (`experiments/collect.py runs/control-diagnostics results/control --replace-reproduced`, which checks it again);
# 18 of the 45 reruns are (the 15 best-lr Adam runs and 3 Acrobot ones); 27 adam and trac runs (all those committed
# 2026-12-13 and Acrobot's TRAC seed 4, summaries without `code`) part from their reruns here at the first update in
# the seventh significant digit, and the code that made them (9fa3133) gives this machine's floats, not theirs:
# another machine or thread setting made them. So the reruns go into results/control-diagnostics, a root of their
# own, and the diagnostics are read there.
$S $ALL --out runs/control-diagnostics --methods adam,trac --seeds 1-5
# and Adam at each env's best lr (the page reads its diagnostics beside those of Adam at 0.01 and TRAC)
.venv/bin/python experiments/aggregate.py results/control --best-setting adam_lr | while read -r env lr; do
    $S --envs "$env" --out runs/control-diagnostics --methods adam_lr --learning-rate "$lr" --seeds 1-5 < /dev/null
done
# Issue 56 (1): which of the authors' three departures moves ours to their outcome on LunarLander, seeds 1-20 as the
# package has: the sigma start alone, the float32 erfi alone, the recovered base iterate (it needs the sigma start:
# from sigma 0 it stays at 0), then all three (a check: ours with the three matches the package's S to 1e-3).
DEP="--envs LunarLander-v3 --out results/control-departures --methods trac_sigma,trac_erfi32,trac_recover,trac_departures"
$S $DEP --seeds 1-5
$S $DEP --seeds 6-20
# Issue 56 (3): C-CHAIN's Control failure of TRAC, MountainCar-v0 on the paper's protocol (episodes capped at 400
# steps, the reference code's cap and this script's default: -400 is the floor), L2-init at the sweep's default
# lambda 1 (not tuned on MountainCar), into a root of its own (results/control-mountaincar: the tables read from
# results/control keep their three envs); then Adam and L2-init at C-CHAIN's lr 1e-3 at seeds 1-10 (Adam's seeds 1-5
# at 1e-3 ran above), L2-init at each env's lambda from above.
$S --envs MountainCar-v0 --out results/control-mountaincar --methods adam,trac,trac_official,mechanic,l2init,frozen \
    --seeds 1-5
CC="--out results/control-cchain"
for seeds in 1-5 6-10; do
    $S --envs CartPole-v1 $CC --methods l2init_cchain --l2-init-coef 0.001 --seeds $seeds
    $S --envs LunarLander-v3 $CC --methods l2init_cchain --l2-init-coef 50 --seeds $seeds
    $S --envs Acrobot-v1 $CC --methods l2init_cchain --l2-init-coef 0.01 --seeds $seeds
done
$S $ALL $CC --methods adam_lr --learning-rate 0.001 --seeds 6-10
