#!/usr/bin/env bash
# The paper's adaptation protocol on the 12 locomotion tasks with the shipped models (cpu budgets, 3 seeds):
# LoLA 20 episodes, ReLA 5, TD3(I) and WSRL 3, ReLA with the trust region and the residual-fit step 5 (1 seed), ReLA
# with the return gate 5 (1 seed), one grid folder per domain, then the summary of those grids and the pointmass grid
# (benchmarks/first_results.sh) by domain and over all 19 tasks. Every call skips the runs already in its CSV, so the
# script resumes where it stopped. Extra arguments go to every adaptation.py call, e.g. --address <ray address> for a
# cluster.
set -euo pipefail
mp="--matmul-precision medium"
for domain in walker cheetah quadruped; do
  out=benchmarks/results/adaptation_dmc/$domain
  grid="--preset cpu --bfm ${domain}_fb --domain $domain --out $out --ray"
  python benchmarks/adaptation.py $grid --algos lola "$@"
  python benchmarks/adaptation.py $grid --algos rela --episodes 5 --eval-every 1 $mp "$@"
  python benchmarks/adaptation.py $grid --algos td3_warm_start --episodes 3 --eval-every 1 $mp "$@"
  python benchmarks/adaptation.py $grid --algos td3_init --episodes 3 --eval-every 1 $mp "$@"
  python benchmarks/adaptation.py $grid --algos rela --set trust_region_min_cos=0.99 --set residual_fit_step=true \
    --seeds 1 --episodes 5 --eval-every 1 $mp "$@"
  python benchmarks/adaptation.py $grid --algos rela --set return_gate=true --seeds 1 --episodes 5 --eval-every 1 $mp "$@"
done
python benchmarks/adaptation_report.py benchmarks/results/adaptation_cpu benchmarks/results/adaptation_dmc/{walker,cheetah,quadruped} \
  --out benchmarks/results/adaptation_dmc/summary.md
