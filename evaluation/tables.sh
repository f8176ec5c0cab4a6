#!/usr/bin/env bash
# Rebuilds every table of EVALUATION.md from the shipped policies (run from
# the repository root after `make build`; the piles are generated into
# .cache on the first run). Each table is one `safepicking eval` command, so
# every method of a table is averaged over the same piles.
# Every table was made again with these commands on 2026-12-23, after the fix that keeps a held
# target awake (EVALUATION.md "A held target that fell asleep, and thrown objects").
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${BIN:-target/debug/safepicking}
LEARNED=${LEARNED:-policies/fusion-lite,policies/conv}
SAME_BUDGET=${SAME_BUDGET:-policies/fusion,policies/fusion-lite-3k,policies/conv-3k,policies/pose}
methods=naive,heuristic,rrt-connect,learned
# Every table down to the YCB-mesh ones was made with the arm-speed law the project had until
# 2026-12-18 (the largest joint at 0.005 rad per physics step), and its policies were trained
# with it; the reference's law (0.005 rad per step in the joint vector's Euclidean norm) is the
# default since, and the tables at the end of this file use it (EVALUATION.md "The reference's
# arm speed").
MAX=(--joint-speed-norm max)

# Table I and II on ycb7 (600 common valid piles from 9000).
"$BIN" eval "${MAX[@]}" --method "$methods" --checkpoint "$LEARNED" --valid 600 \
    --piles-dir .cache/eval-piles --json evaluation/table1.json --png evaluation/table1.png
"$BIN" eval "${MAX[@]}" --method "$methods" --checkpoint "$LEARNED" --valid 600 --noise \
    --piles-dir .cache/eval-piles --json evaluation/table2.json --png evaluation/table2.png
# Table II's methods again with the fusion-lite trained with pose noise
# (2026-12-17: run on freshly generated piles, see EVALUATION.md).
"$BIN" eval "${MAX[@]}" --method "$methods" --checkpoint "$LEARNED,policies/fusion-lite-noise" --valid 600 --noise \
    --piles-dir .cache/eval-piles --json evaluation/table2-noise-trained.json --png evaluation/table2-noise-trained.png
# The same-budget comparison (3 000 iterations).
"$BIN" eval "${MAX[@]}" --method heuristic,rrt-connect,learned --checkpoint "$SAME_BUDGET" --valid 600 \
    --piles-dir .cache/eval-piles --json evaluation/budget3k-table1.json --png evaluation/budget3k-table1.png
"$BIN" eval "${MAX[@]}" --method heuristic,rrt-connect,learned --checkpoint "$SAME_BUDGET,policies/fusion-noise,policies/pose-noise" --valid 600 --noise \
    --piles-dir .cache/eval-piles --json evaluation/budget3k-table2.json --png evaluation/budget3k-table2.png
# The same budget with a second training seed of each network (policies/NAME-seed1:
# `safepicking train --config config/policy-NAME.toml --seed 1`).
"$BIN" eval "${MAX[@]}" --method heuristic,rrt-connect,learned \
    --checkpoint policies/fusion,policies/fusion-seed1,policies/fusion-lite-3k,policies/fusion-lite-3k-seed1,policies/conv-3k,policies/conv-3k-seed1,policies/pose,policies/pose-seed1 \
    --valid 600 --piles-dir .cache/eval-piles --json evaluation/budget3k-seeds-table1.json --png evaluation/budget3k-seeds-table1.png
"$BIN" eval "${MAX[@]}" --method heuristic,rrt-connect,learned \
    --checkpoint policies/fusion,policies/fusion-seed1,policies/fusion-lite-3k,policies/fusion-lite-3k-seed1,policies/conv-3k,policies/conv-3k-seed1,policies/pose,policies/pose-seed1 \
    --valid 600 --noise --piles-dir .cache/eval-piles --json evaluation/budget3k-seeds-table2.json --png evaluation/budget3k-seeds-table2.png
# The exact fusion at the 12 000-iteration budget (policies/fusion-12k, ckpt 11000, chosen on
# the validation piles: evaluation/validation-fusion-12k.json) beside fusion-lite and the
# 3 000-iteration fusion, on the same 600 piles.
"$BIN" eval "${MAX[@]}" --method "$methods" --checkpoint policies/fusion-lite,policies/fusion,policies/fusion-12k \
    --valid 600 --piles-dir .cache/eval-piles --json evaluation/table1-fusion-12k.json
# The exact fusion at the reference batch of 128 (policies/fusion-b128, chosen on the validation
# piles: evaluation/validation-fusion-b128.json) beside the Pose+Raw policies shipped before.
"$BIN" eval "${MAX[@]}" --method "$methods" --checkpoint policies/fusion-lite,policies/fusion-12k,policies/fusion-b128 \
    --valid 600 --piles-dir .cache/eval-piles --json evaluation/table1-fusion-b128.json
# The same under Table II's pose noise.
"$BIN" eval "${MAX[@]}" --method heuristic,rrt-connect,learned --checkpoint policies/fusion-lite,policies/fusion-b128 \
    --valid 600 --noise --piles-dir .cache/eval-piles --json evaluation/table2-fusion-b128.json
# The three inputs at batch 128 and 12 000 iterations: Pose+Raw, Pose-only and Raw-only
# (policies/pose-b128, policies/conv-b128 and its second seed policies/conv-b128-seed1 chosen on
# the validation piles: evaluation/validation-{pose,conv}-b128*.json), and the batch-32 Raw-only
# (conv) beside them.
"$BIN" eval "${MAX[@]}" --method heuristic,rrt-connect,learned \
    --checkpoint policies/fusion-b128,policies/pose-b128,policies/conv-b128,policies/conv-b128-seed1,policies/conv \
    --valid 600 --piles-dir .cache/eval-piles --json evaluation/table1-b128-networks.json
"$BIN" eval "${MAX[@]}" --method heuristic,rrt-connect,learned --checkpoint policies/fusion-b128,policies/pose-b128,policies/conv-b128 \
    --valid 600 --noise --piles-dir .cache/eval-piles --json evaluation/table2-b128-networks.json
# The exact fusion at the 3 000-iteration batch-32 budget trained with the velocity term in the
# reward (config/policy-fusion-vel.toml, weight 1, and policy-fusion-vel3.toml, weight 3; two
# seeds each, chosen on the validation piles: evaluation/validation-3k-fusion-vel*.json) beside
# policies/fusion's two seeds trained without it.
"$BIN" eval "${MAX[@]}" --method heuristic,rrt-connect,learned \
    --checkpoint policies/fusion,policies/fusion-seed1,policies/fusion-vel,policies/fusion-vel-seed1,policies/fusion-vel3,policies/fusion-vel3-seed1 \
    --valid 600 --piles-dir .cache/eval-piles --json evaluation/budget3k-vel-table1.json --png evaluation/budget3k-vel-table1.png
# The same at fusion-12k's budget (12 000 iterations, batch 32; config/policy-fusion-vel-12k.toml,
# chosen on the validation piles: evaluation/validation-fusion-vel-12k.json) beside fusion-12k.
"$BIN" eval "${MAX[@]}" --method heuristic,rrt-connect,learned --checkpoint policies/fusion-12k,policies/fusion-vel-12k,policies/fusion-vel-12k-seed1 \
    --valid 600 --piles-dir .cache/eval-piles --json evaluation/table1-fusion-vel-12k.json
# Perception in the loop: every method on the wrist-camera map's observations and on the truth,
# the same 100 piles (issue 17).
"$BIN" eval "${MAX[@]}" --method "$methods" --checkpoint policies/fusion-lite,policies/fusion,policies/conv \
    --perception mapped,truth --valid 100 --piles-dir .cache/eval-piles \
    --json evaluation/perception.json --png evaluation/perception.png
# Table I on the paper's seven YCB meshes (policies trained on ycb7).
if [ -d ../shared/ycb ]; then
    "$BIN" eval "${MAX[@]}" --method "$methods" --checkpoint policies/fusion-lite --objects ../shared/ycb --valid 600 \
        --piles-dir .cache/eval-piles-ycb --json evaluation/ycb-table1.json --png evaluation/ycb-table1.png
    # The same piles with the three batch-128 networks (all trained on ycb7) beside fusion-lite.
    "$BIN" eval "${MAX[@]}" --method "$methods" \
        --checkpoint policies/fusion-lite,policies/fusion-b128,policies/pose-b128,policies/conv-b128 \
        --objects ../shared/ycb --valid 600 --piles-dir .cache/eval-piles-ycb \
        --json evaluation/ycb-table1-b128.json --png evaluation/ycb-table1-b128.png
fi
# The reference's arm speed (the default law): the three inputs at batch 128 with the baselines,
# without and with pose noise, and on the seven YCB meshes (every policy trained with the old law).
"$BIN" eval --method "$methods" \
    --checkpoint policies/fusion-b128,policies/pose-b128,policies/conv-b128,policies/conv-b128-seed1 \
    --valid 600 --piles-dir .cache/eval-piles --json evaluation/table1-l2.json --png evaluation/table1-l2.png
"$BIN" eval --method heuristic,rrt-connect,learned --checkpoint policies/fusion-b128,policies/pose-b128,policies/conv-b128 \
    --valid 600 --noise --piles-dir .cache/eval-piles --json evaluation/table2-l2.json
if [ -d ../shared/ycb ]; then
    "$BIN" eval --method "$methods" --checkpoint policies/fusion-b128,policies/pose-b128,policies/conv-b128 \
        --objects ../shared/ycb --valid 600 --piles-dir .cache/eval-piles-ycb --json evaluation/ycb-table1-l2.json
fi
# The exact fusion at the 3 000-iteration batch-32 budget trained with the reference's arm speed
# (config/policy-fusion-l2.toml, two seeds, chosen on the validation piles:
# evaluation/validation-3k-fusion-l2*.json) beside policies/fusion's two seeds trained with the
# old law, all evaluated with the reference's.
"$BIN" eval --method heuristic,rrt-connect,learned \
    --checkpoint policies/fusion,policies/fusion-seed1,policies/fusion-l2,policies/fusion-l2-seed1 \
    --valid 600 --piles-dir .cache/eval-piles --json evaluation/budget3k-l2-table1.json --png evaluation/budget3k-l2-table1.png
# The exact fusion at batch 128 and 12 000 iterations trained with the reference's arm speed
# (config/policy-fusion-b128-l2.toml, one seed, chosen on the validation piles:
# evaluation/validation-fusion-b128-l2.json) beside fusion-b128 trained with the old law, all
# evaluated with the reference's; without and with pose noise, and on the seven YCB meshes.
"$BIN" eval --method "$methods" --checkpoint policies/fusion-b128,policies/fusion-b128-l2 \
    --valid 600 --piles-dir .cache/eval-piles --json evaluation/table1-b128-l2.json --png evaluation/table1-b128-l2.png
"$BIN" eval --method heuristic,rrt-connect,learned --checkpoint policies/fusion-b128,policies/fusion-b128-l2 \
    --valid 600 --noise --piles-dir .cache/eval-piles --json evaluation/table2-b128-l2.json
if [ -d ../shared/ycb ]; then
    "$BIN" eval --method "$methods" --checkpoint policies/fusion-b128,policies/fusion-b128-l2 \
        --objects ../shared/ycb --valid 600 --piles-dir .cache/eval-piles-ycb --json evaluation/ycb-table1-b128-l2.json
fi
# Its second seed (2026-12-24, second session: --seed 1, chosen on the validation piles:
# evaluation/validation-fusion-b128-l2-seed1.json) beside seed 0 and fusion-b128.
B128L2=policies/fusion-b128,policies/fusion-b128-l2,policies/fusion-b128-l2-seed1
"$BIN" eval --method "$methods" --checkpoint "$B128L2" \
    --valid 600 --piles-dir .cache/eval-piles --json evaluation/table1-b128-l2-seeds.json --png evaluation/table1-b128-l2-seeds.png
"$BIN" eval --method heuristic,rrt-connect,learned --checkpoint "$B128L2" \
    --valid 600 --noise --piles-dir .cache/eval-piles --json evaluation/table2-b128-l2-seeds.json
if [ -d ../shared/ycb ]; then
    "$BIN" eval --method "$methods" --checkpoint "$B128L2" \
        --objects ../shared/ycb --valid 600 --piles-dir .cache/eval-piles-ycb --json evaluation/ycb-table1-b128-l2-seeds.json
fi
# The exact fusion at batch 32 and 12 000 iterations trained with the reference's arm speed
# (config/policy-fusion-12k-l2.toml, one seed, chosen on the validation piles:
# evaluation/validation-fusion-12k-l2.json) beside fusion-12k trained with the old law.
"$BIN" eval --method heuristic,rrt-connect,learned --checkpoint policies/fusion-12k,policies/fusion-12k-l2 \
    --valid 600 --piles-dir .cache/eval-piles --json evaluation/table1-12k-l2.json
# The suction joint as soft as the contacts, as the reference's constraint (2026-12-24):
# the baselines, fusion-l2 (two seeds, trained with the rigid joint), fusion-contact-l2 (two
# seeds, config/policy-fusion-contact-l2.toml, trained and chosen with the soft joint:
# evaluation/validation-3k-fusion-contact-l2*.json) and fusion-b128-l2, with each joint.
SOFT=policies/fusion-l2,policies/fusion-l2-seed1,policies/fusion-contact-l2,policies/fusion-contact-l2-seed1,policies/fusion-b128-l2
for stiffness in contact rigid; do
    "$BIN" eval --suction-stiffness "$stiffness" --method "$methods" --checkpoint "$SOFT" --valid 600 \
        --piles-dir .cache/eval-piles --json "evaluation/table1-suction-$stiffness.json" --png "evaluation/table1-suction-$stiffness.png"
done
if [ -d ../shared/ycb ]; then
    "$BIN" eval --suction-stiffness contact --method "$methods" --checkpoint policies/fusion-b128-l2 \
        --objects ../shared/ycb --valid 600 --piles-dir .cache/eval-piles-ycb --json evaluation/ycb-table1-suction-contact.json
fi
"$BIN" eval --suction-stiffness contact --noise --method heuristic,rrt-connect,learned --checkpoint policies/fusion-b128-l2 \
    --valid 600 --piles-dir .cache/eval-piles --json evaluation/table2-suction-contact.json
# The exact fusion at batch 128 and 12 000 iterations trained with the contact-soft suction
# (config/policy-fusion-b128-contact-l2.toml, one seed, chosen on the validation piles with that
# joint: evaluation/validation-fusion-b128-contact-l2.json) beside fusion-b128-l2's two seeds
# (trained with the rigid joint), evaluated with the soft joint: without and with pose noise,
# on the YCB meshes; and with the rigid joint (its baselines and seeds are table1-b128-l2-seeds).
B128C=policies/fusion-b128-l2,policies/fusion-b128-l2-seed1,policies/fusion-b128-contact-l2
"$BIN" eval --suction-stiffness contact --method "$methods" --checkpoint "$B128C" --valid 600 \
    --piles-dir .cache/eval-piles --json evaluation/table1-b128-contact.json --png evaluation/table1-b128-contact.png
"$BIN" eval --suction-stiffness contact --noise --method heuristic,rrt-connect,learned --checkpoint "$B128C" --valid 600 \
    --piles-dir .cache/eval-piles --json evaluation/table2-b128-contact.json
if [ -d ../shared/ycb ]; then
    "$BIN" eval --suction-stiffness contact --method "$methods" --checkpoint "$B128C" \
        --objects ../shared/ycb --valid 600 --piles-dir .cache/eval-piles-ycb --json evaluation/ycb-table1-b128-contact.json
fi
"$BIN" eval --method heuristic,learned --checkpoint policies/fusion-b128-contact-l2 --valid 600 \
    --piles-dir .cache/eval-piles --json evaluation/table1-b128-contact-rigid.json
# The exact fusion at batch 128 taken on from fusion-b128-l2's 12 000 iterations to 18 000
# (2026-12-24, third session: config/policy-fusion-b128-18k-l2.toml with --init-from
# policies/fusion-b128-l2, chosen on the validation piles:
# evaluation/validation-fusion-b128-18k-l2.json) beside the two 12 000-iteration seeds;
# without and with pose noise, and on the seven YCB meshes.
B128X=policies/fusion-b128-l2,policies/fusion-b128-l2-seed1,policies/fusion-b128-18k-l2
"$BIN" eval --method "$methods" --checkpoint "$B128X" --valid 600 \
    --piles-dir .cache/eval-piles --json evaluation/table1-b128-18k-l2.json --png evaluation/table1-b128-18k-l2.png
"$BIN" eval --method heuristic,rrt-connect,learned --checkpoint "$B128X" --valid 600 --noise \
    --piles-dir .cache/eval-piles --json evaluation/table2-b128-18k-l2.json
# Its two unchosen checkpoints on the test piles, for the record (runs/... is not shipped: the
# run directory of `safepicking train --config config/policy-fusion-b128-18k-l2.toml --init-from ...`).
if [ -d runs/policy-fusion-b128-18k-l2/checkpoints ]; then
    C=runs/policy-fusion-b128-18k-l2/checkpoints
    "$BIN" eval --method heuristic,learned --checkpoint "$C/ckpt-0000017000,$C/ckpt-0000018000" --valid 600 \
        --piles-dir .cache/eval-piles --json evaluation/table1-b128-18k-l2-unchosen.json
fi
if [ -d ../shared/ycb ]; then
    "$BIN" eval --method "$methods" --checkpoint "$B128X" \
        --objects ../shared/ycb --valid 600 --piles-dir .cache/eval-piles-ycb --json evaluation/ycb-table1-b128-18k-l2.json
fi
# The three inputs at batch 128 and 12 000 iterations, all trained with the reference's arm speed
# (2026-12-24, fourth session: config/policy-pose-b128-l2.toml, config/policy-conv-b128-l2.toml and
# conv's --seed 1; fifth session: pose's --seed 1; each chosen on the validation piles:
# evaluation/validation-{pose,conv}-b128-l2*.json)
# beside fusion-b128-l2's two seeds: without and with pose noise, and on the seven YCB meshes.
B128N=policies/fusion-b128-l2,policies/fusion-b128-l2-seed1,policies/pose-b128-l2,policies/pose-b128-l2-seed1,policies/conv-b128-l2,policies/conv-b128-l2-seed1
"$BIN" eval --method "$methods" --checkpoint "$B128N" --valid 600 \
    --piles-dir .cache/eval-piles --json evaluation/table1-b128-networks-l2.json --png evaluation/table1-b128-networks-l2.png
"$BIN" eval --method heuristic,rrt-connect,learned --checkpoint "$B128N" --valid 600 --noise \
    --piles-dir .cache/eval-piles --json evaluation/table2-b128-networks-l2.json
if [ -d ../shared/ycb ]; then
    "$BIN" eval --method "$methods" --checkpoint "$B128N" \
        --objects ../shared/ycb --valid 600 --piles-dir .cache/eval-piles-ycb --json evaluation/ycb-table1-b128-networks-l2.json
fi
# The Raw-only network at batch 32 and 12 000 iterations trained with the reference's arm speed
# (config/policy-conv-l2.toml, chosen on validation: evaluation/validation-conv-l2.json) beside
# the old-law policies/conv.
"$BIN" eval --method heuristic,learned --checkpoint policies/conv,policies/conv-l2 --valid 600 \
    --piles-dir .cache/eval-piles --json evaluation/table1-conv-l2.json
# fusion-lite the same way (config/policy-fusion-lite-l2.toml, evaluation/validation-fusion-lite-l2.json)
# beside the old-law policies/fusion-lite.
"$BIN" eval --method heuristic,learned --checkpoint policies/fusion-lite,policies/fusion-lite-l2 --valid 600 \
    --piles-dir .cache/eval-piles --json evaluation/table1-fusion-lite-l2.json
# The exact fusion at batch 128 with the reference's arm speed and the velocity term in the reward
# (2026-12-24, fifth session: config/policy-fusion-b128-vel-l2.toml, chosen on validation:
# evaluation/validation-fusion-b128-vel-l2.json) beside fusion-b128-l2's two seeds without the term.
"$BIN" eval --method heuristic,rrt-connect,learned \
    --checkpoint policies/fusion-b128-l2,policies/fusion-b128-l2-seed1,policies/fusion-b128-vel-l2 --valid 600 \
    --piles-dir .cache/eval-piles --json evaluation/table1-fusion-b128-vel-l2.json
# The exact fusion at batch 128 with the reference's arm speed trained with the reference's pose
# noise (`train.py --noise`; 2026-12-24, sixth session: config/policy-fusion-b128-noise-l2.toml,
# chosen on validation without noise: evaluation/validation-fusion-b128-noise-l2.json) beside
# fusion-b128-l2's two seeds trained without it: without and with pose noise, and on the YCB meshes.
# Heuristic, RRT-Connect and the policies CHECKPOINTS on Table I's 600 piles, with pose noise,
# and on the YCB meshes: evaluation/{table1,table2,ycb-table1}-NAME.json.
noise_trained_tables() {
    local name=$1 checkpoints=$2
    "$BIN" eval --method heuristic,rrt-connect,learned --checkpoint "$checkpoints" --valid 600 \
        --piles-dir .cache/eval-piles --json "evaluation/table1-$name.json"
    "$BIN" eval --method heuristic,rrt-connect,learned --checkpoint "$checkpoints" --valid 600 --noise \
        --piles-dir .cache/eval-piles --json "evaluation/table2-$name.json"
    if [ -d ../shared/ycb ]; then
        "$BIN" eval --method heuristic,rrt-connect,learned --checkpoint "$checkpoints" \
            --objects ../shared/ycb --valid 600 --piles-dir .cache/eval-piles-ycb --json "evaluation/ycb-table1-$name.json"
    fi
}
noise_trained_tables fusion-b128-noise-l2 \
    policies/fusion-b128-l2,policies/fusion-b128-l2-seed1,policies/fusion-b128-noise-l2
# The exact Pose-only network at batch 128 with the reference's arm speed trained with the
# reference's pose noise (the paper's `openloop_pose_net-noise`; 2026-12-24, seventh session:
# config/policy-pose-b128-noise-l2.toml, chosen on validation without noise:
# evaluation/validation-pose-b128-noise-l2.json) beside pose-b128-l2's two seeds trained without
# it and the Pose+Raw network trained with it: without and with pose noise, and on the YCB meshes.
noise_trained_tables pose-b128-noise-l2 \
    policies/pose-b128-l2,policies/pose-b128-l2-seed1,policies/pose-b128-noise-l2,policies/fusion-b128-noise-l2
