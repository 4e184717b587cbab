#!/usr/bin/env bash
# The README's picture: walker-walk at zero-shot beside the same shipped model after LoLA's 20
# episodes (the README's walker command, seed 1), rendered offscreen into docs/walker_walk.gif.
# Run from the repository root; logs land in ${LOGS:-logs}.
set -euo pipefail
logs=${LOGS:-logs}
env_id=sb3_latent/walker-walk-latent-v0
python -m sb3_latent.train --algo lola --env "$env_id" --eval-freq 5000 --eval-episodes 10 --seed 1 --num-threads 1 \
    --log-folder "$logs"
run=$(ls -dv "$logs"/lola/sb3_latent-walker-walk-latent-v0_* | tail -1)  # the run just made
MUJOCO_GL=egl python -m sb3_latent.record --env "$env_id" --zero-shot -i "$run/sb3_latent-walker-walk-latent-v0.zip" \
    --name "LoLA, 20 episodes" -n 400 --every 5 --size 160 120 --fps 12 --out docs/walker_walk.gif
