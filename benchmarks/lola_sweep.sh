#!/usr/bin/env bash
# LoLA's defaults, picked by a sweep across the 7 pointmass tasks as the paper did (appendix
# "Hyperparameters"): learning rate x lookahead horizon x reset probability x sigma of the
# latent Gaussian, 1 seed (100, kept apart from the evaluation seeds 0-2), 10 episodes of
# adaptation, improvement at the end. Results: benchmarks/results/lola_sweep/ (runs.csv,
# adaptation.md, sweep.md); the sweep on an earlier model is in lola_sweep_previous_model/.
set -euo pipefail
python benchmarks/adaptation.py --preset cpu --algos lola --seeds 1 --seed-offset 100 --episodes 10 --eval-every 10 \
    --set learning_rate=0.05,0.15 --set lookahead_horizon=100,250 --set reset_prob=0,0.5 \
    --set policy_kwargs.log_std_init=-2.303,-1.386,-0.693 \
    --ray --out benchmarks/results/lola_sweep "$@"
