#!/usr/bin/env bash
# The first results on the shipped pointmass FB (cpu budgets; see benchmarks/results/adaptation_cpu/adaptation.md).
# All 7 tasks x 3 seeds. LoLA: 20 episodes. ReLA: 5 episodes; TD3(I) and WSRL: 3 episodes (they
# train at ~90 and ~27 env steps/s here with bf16 matmuls, ~70 and ~15 without).
set -euo pipefail
out=benchmarks/results/adaptation_cpu
python benchmarks/adaptation.py --preset cpu --algos lola --ray --out $out
python benchmarks/adaptation.py --preset cpu --algos rela --episodes 5 --eval-every 1 --matmul-precision medium --ray --out $out
python benchmarks/adaptation.py --preset cpu --algos td3_init,td3_warm_start --episodes 3 --eval-every 1 \
    --matmul-precision medium --ray --out $out
