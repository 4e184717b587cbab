#!/usr/bin/env bash
# The first results on the shipped pointmass FB (cpu budgets; see benchmarks/results/adaptation_cpu/adaptation.md).
# LoLA: 7 tasks x 3 seeds x 20 episodes. ReLA: 7 x 3 x 5 episodes. TD3(I): 7 x 3 x 3 episodes.
# ReLA with a critic warm-up (3 tasks x 3 seeds x 5 episodes) and ReLA with a trust region on z
# (all 7 tasks x 3 seeds x 5 episodes): the two early-drop remedies. WSRL: 7 tasks x 3 seeds x 3 episodes.
# ReLA with the trust region and the residual-fit step together, and ReLA with the return gate (each 7 tasks x 1 seed
# x 5 episodes). ReLA and the
# TD3s train at ~80 and ~25 env steps/s here (bf16 matmuls), which sets their budgets.
# About 90 min in all on 2 cores.
# Another BFM: BFM=<checkpoint or shipped name> OUT=<folder> bash benchmarks/first_results.sh
# (e.g. the previous model's grid in benchmarks/results/adaptation_cpu_previous_model/).
set -euo pipefail
# Extra arguments go to every adaptation.py call, e.g. --address <ray address> for a cluster.
out=${OUT:-benchmarks/results/adaptation_cpu}
bfm=${BFM:+--bfm $BFM}
mp="--matmul-precision medium"
python benchmarks/adaptation.py --preset cpu --algos lola $bfm --ray --out $out "$@"
python benchmarks/adaptation.py --preset cpu --algos rela --episodes 5 --eval-every 1 $mp $bfm --ray --out $out "$@"
python benchmarks/adaptation.py --preset cpu --algos td3_init --episodes 3 --eval-every 1 $mp $bfm --ray --out $out "$@"
python benchmarks/adaptation.py --preset cpu --algos rela --set critic_warmup_steps=1000 \
    --tasks reach_top_left,reach_top_right,loop --episodes 5 --eval-every 1 $mp $bfm --ray --out $out "$@"
python benchmarks/adaptation.py --preset cpu --algos td3_warm_start --seeds 3 --episodes 3 --eval-every 1 $mp $bfm --ray --out $out "$@"
python benchmarks/adaptation.py --preset cpu --algos rela --set trust_region_min_cos=0.99 \
    --tasks reach_top_left,reach_top_right,loop --episodes 5 --eval-every 1 $mp $bfm --ray --out $out "$@"
python benchmarks/adaptation.py --preset cpu --algos rela --set trust_region_min_cos=0.99 \
    --tasks reach_bottom_left,reach_bottom_right,square,fast_slow --episodes 5 --eval-every 1 $mp $bfm --ray --out $out "$@"
python benchmarks/adaptation.py --preset cpu --algos rela --set trust_region_min_cos=0.99 --set residual_fit_step=true \
    --seeds 1 --episodes 5 --eval-every 1 $mp $bfm --ray --out $out "$@"
python benchmarks/adaptation.py --preset cpu --algos rela --set return_gate=true \
    --seeds 1 --episodes 5 --eval-every 1 $mp $bfm --ray --out $out "$@"
