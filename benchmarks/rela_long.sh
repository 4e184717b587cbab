#!/usr/bin/env bash
# ReLA past its early drop (issue 22, part 2), with the shipped models, on local Ray (extra arguments go to every
# adaptation.py call, e.g. --address <ray address> for a cluster). Every call skips the runs already in its CSV.
#
#   bash benchmarks/rela_long.sh sweep   # UTD (gradient_steps 1, 4) x actor delay (policy_delay 1, 4), 10 episodes,
#                                        # one task per domain, seeds 100-101 (apart from the long runs' seeds)
#   bash benchmarks/rela_long.sh long    # 50 episodes, evaluated every 5, on 2 tasks per domain, 2 seeds: ReLA with
#                                        # each domain's settings, its trust region, z-acceptance and residual-fit
#                                        # step variants, the trust region and the residual-fit step together, the
#                                        # return gate (1 and 3 episodes per candidate), LoLA at the same env-step
#                                        # budget (its zoo learning rate 0.15 and the paper's 0.05), and TD3(I) on
#                                        # one task per domain, one seed
#   bash benchmarks/rela_long.sh long-100   # plain ReLA (each domain's settings) on the long runs' tasks and seeds
#                                        # to 100 episodes, evaluated every 5, in benchmarks/results/rela_long_100/
#   bash benchmarks/rela_long.sh gate    # the return gate (3 episodes per candidate) on the other 11 of the 19 tasks,
#                                        # 20 episodes, evaluated every 5, seed 0: with the long runs' first 20
#                                        # episodes, the gate on all 19 tasks
#   bash benchmarks/rela_long.sh gate-long   # the same 11 tasks past 20 episodes: 50 episodes, evaluated every 5,
#                                        # seeds 0-1, in benchmarks/results/return_gate_long/
#   bash benchmarks/rela_long.sh gate-variants   # three changes of the gate, 50 episodes, evaluated every 5, where
#                                        # it (3 episodes) fell or dipped below zero-shot (quadruped run and jump seed 1,
#                                        # walk seed 0) and two where it gained (walker walk seed 0, cheetah run seed 1):
#                                        # return_gate_paired (duels from shared reset states; also seed 0 of quadruped
#                                        # run, walker run, cheetah walk_backward, pointmass reach_top_left and loop),
#                                        # return_gate_margin=1, 5 episodes per
#                                        # candidate (quadruped run seed 1 only), in
#                                        # benchmarks/results/return_gate_variants/
#
# A domain's sweep winner goes to the long runs as RELA_SET_<domain>, e.g.
# RELA_SET_walker="--set gradient_steps=4 --set policy_delay=1" (default: the zoo's UTD 1, delay 1);
# benchmarks/rank_sweep.py ranks a sweep folder's variants. UTD 8 is left out: it costs 8x per env step.
set -euo pipefail
stage=${1:?usage: rela_long.sh sweep|long|long-100|gate|gate-long|gate-variants [adaptation.py arguments]}
shift
mp="--matmul-precision medium"
declare -A sweep_task=([pointmass_maze]=reach_top_left [walker]=walk [cheetah]=walk_backward [quadruped]=stand)
declare -A long_tasks=([pointmass_maze]=reach_top_left,loop [walker]=walk,run [cheetah]=walk_backward,run [quadruped]=stand,walk)
declare -A gate_tasks=([pointmass_maze]=reach_top_right,reach_bottom_left,reach_bottom_right,square,fast_slow
  [walker]=stand,flip [cheetah]=walk,run_backward [quadruped]=run,jump)
declare -A td3_task=([pointmass_maze]=loop [walker]=walk [cheetah]=walk_backward [quadruped]=stand)
for domain in pointmass_maze walker cheetah quadruped; do
  base="--preset cpu --bfm ${domain}_fb --domain $domain --ray $mp"
  if [ "$stage" = sweep ]; then
    python benchmarks/adaptation.py $base --algos rela --tasks "${sweep_task[$domain]}" --seeds 2 --seed-offset 100 \
      --episodes 10 --eval-every 5 --set gradient_steps=1,4 --set policy_delay=1,4 \
      --out benchmarks/results/rela_sweep/$domain "$@"
  elif [ "$stage" = long ]; then
    var=RELA_SET_$domain
    long="$base --episodes 50 --eval-every 5 --out benchmarks/results/rela_long/$domain"
    python benchmarks/adaptation.py $long --algos rela --tasks "${long_tasks[$domain]}" --seeds 2 ${!var:-} "$@"
    python benchmarks/adaptation.py $long --algos rela --tasks "${long_tasks[$domain]}" --seeds 2 ${!var:-} \
      --set trust_region_min_cos=0.99 "$@"
    python benchmarks/adaptation.py $long --algos rela --tasks "${long_tasks[$domain]}" --seeds 2 ${!var:-} \
      --set z_acceptance=base "$@"
    python benchmarks/adaptation.py $long --algos rela --tasks "${long_tasks[$domain]}" --seeds 2 ${!var:-} \
      --set residual_fit_step=true "$@"
    python benchmarks/adaptation.py $long --algos rela --tasks "${long_tasks[$domain]}" --seeds 2 ${!var:-} \
      --set trust_region_min_cos=0.99 --set residual_fit_step=true "$@"
    python benchmarks/adaptation.py $long --algos rela --tasks "${long_tasks[$domain]}" --seeds 2 ${!var:-} \
      --set return_gate=true "$@"
    python benchmarks/adaptation.py $long --algos rela --tasks "${long_tasks[$domain]}" --seeds 2 ${!var:-} \
      --set return_gate=true --set return_gate_episodes=3 "$@"
    python benchmarks/adaptation.py $long --algos lola --tasks "${long_tasks[$domain]}" --seeds 2 "$@"
    python benchmarks/adaptation.py $long --algos lola --tasks "${long_tasks[$domain]}" --seeds 2 \
      --set learning_rate=0.05 "$@"
    python benchmarks/adaptation.py $long --algos td3_init --tasks "${td3_task[$domain]}" --seeds 1 "$@"
  elif [ "$stage" = long-100 ]; then
    var=RELA_SET_$domain
    python benchmarks/adaptation.py $base --algos rela --tasks "${long_tasks[$domain]}" --seeds 2 --episodes 100 \
      --eval-every 5 ${!var:-} --out benchmarks/results/rela_long_100/$domain "$@"
  elif [ "$stage" = gate ]; then
    python benchmarks/adaptation.py $base --algos rela --tasks "${gate_tasks[$domain]}" --seeds 1 --episodes 20 \
      --eval-every 5 --set return_gate=true --set return_gate_episodes=3 --out benchmarks/results/return_gate/$domain "$@"
  elif [ "$stage" = gate-long ]; then
    python benchmarks/adaptation.py $base --algos rela --tasks "${gate_tasks[$domain]}" --seeds 2 --episodes 50 \
      --eval-every 5 --set return_gate=true --set return_gate_episodes=3 --out benchmarks/results/return_gate_long/$domain "$@"
  elif [ "$stage" = gate-variants ]; then
    gate="$base --algos rela --episodes 50 --eval-every 5 --set return_gate=true --out benchmarks/results/return_gate_variants/$domain"
    for variant in "--set return_gate_paired=true" "--set return_gate_margin=1.0"; do
      v="$gate --set return_gate_episodes=3 $variant"
      case $domain in
        quadruped)
          python benchmarks/adaptation.py $v --tasks run,jump --seeds 1 --seed-offset 1 "$@"
          python benchmarks/adaptation.py $v --tasks walk --seeds 1 "$@" ;;
        walker) python benchmarks/adaptation.py $v --tasks walk --seeds 1 "$@" ;;
        cheetah) python benchmarks/adaptation.py $v --tasks run --seeds 1 --seed-offset 1 "$@" ;;
      esac
    done
    if [ "$domain" = quadruped ]; then
      python benchmarks/adaptation.py $gate --set return_gate_episodes=5 --tasks run --seeds 1 --seed-offset 1 "$@"
      python benchmarks/adaptation.py $gate --set return_gate_episodes=3 --set return_gate_paired=true --tasks run --seeds 1 "$@"
    else
      declare -A paired_tasks=([pointmass_maze]=reach_top_left,loop [walker]=run [cheetah]=walk_backward)
      python benchmarks/adaptation.py $gate --set return_gate_episodes=3 --set return_gate_paired=true \
        --tasks "${paired_tasks[$domain]}" --seeds 1 "$@"
    fi
  else
    echo "rela_long.sh: unknown stage $stage (sweep, long, long-100, gate, gate-long or gate-variants)" >&2
    exit 2
  fi
done
if [ "$stage" = long ]; then
  python benchmarks/adaptation_report.py benchmarks/results/rela_long/{pointmass_maze,walker,cheetah,quadruped} \
    --out benchmarks/results/rela_long/summary.md
elif [ "$stage" = long-100 ]; then
  python benchmarks/adaptation_report.py benchmarks/results/rela_long_100/{pointmass_maze,walker,cheetah,quadruped} \
    --out benchmarks/results/rela_long_100/summary.md
elif [ "$stage" = gate ] || [ "$stage" = gate-long ]; then
  python benchmarks/adaptation_report.py benchmarks/results/{return_gate,return_gate_long,rela_long}/{pointmass_maze,walker,cheetah,quadruped} \
    --algos "rela[return_gate=True,return_gate_episodes=3]" --budget 20 --out benchmarks/results/return_gate/summary.md
  python benchmarks/adaptation_report.py benchmarks/results/{return_gate_long,rela_long}/{pointmass_maze,walker,cheetah,quadruped} \
    --algos "rela[return_gate=True,return_gate_episodes=3]" --out benchmarks/results/return_gate_long/summary.md
elif [ "$stage" = gate-variants ]; then
  python benchmarks/adaptation_report.py benchmarks/results/return_gate_variants/{pointmass_maze,walker,cheetah,quadruped} \
    --out benchmarks/results/return_gate_variants/summary.md
fi
