#!/bin/bash
# Plain behaviour cloning on the same data, seeds 1–8, at Adam 3e-4 and 1e-3: the imitation a π of
# this shape reaches in 2000 updates (40 episodes each), written to bc.csv.
cd /work/main
out=docs/results/near-expert/after/pi-lr/bc.csv
for lr in 3e-4 1e-3; do
  for s in 1 2 3 4 5 6 7 8; do
    OMP_NUM_THREADS=1 .venv/bin/python scripts/bc_state.py --dataset runs/near_expert-cpu/data/push-expert \
      --normalise --updates 2000 --episodes 40 --seed $s --lr $lr --csv $out
  done
done
