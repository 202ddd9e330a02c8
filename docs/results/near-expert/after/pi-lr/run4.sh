#!/bin/bash
# π's own learning rate (pi_lr = 1e-3, against the shared 3e-4): as shipped and with the three
# factors off, seeds 1–8, 2000 offline updates, π alone on 40 episodes. Seed 1 as shipped is run
# again first, as a check that this machine reproduces the committed runs.
cd /work/main
BIN=/tmp/pi26/bin/fowm-agent
D=runs/near_expert-cpu/data/push-expert
CPU="--set mlp_dim=256 --set enc_dim=128 --set batch_size=128 --set num_samples=128 --set num_elites=16 --set iterations=3 --set eval_episodes=20"
job() { arm=$1; s=$2; shift 2; out=/tmp/pi26/$arm-s$s
  [ -f $out/eval_pi40.csv ] && return
  OMP_NUM_THREADS=1 $BIN train --task xarm/push --method fowm --dataset $D --out $out --seed $s \
    --set offline_steps=2000 --set train_steps=0 --set eval_freq=2000 $CPU "$@" > $out.log 2>&1 &&
  OMP_NUM_THREADS=1 $BIN eval --checkpoint $out/checkpoint.safetensors --episodes 40 --policy pi --csv $out/eval_pi40.csv >> $out.log 2>&1
}
job default 1 &
job pilr1e-3 1 --set pi_lr=1e-3
wait
for s in 1 2 3 4 5 6 7 8; do
  job beta0-fp32-pi1-pilr1e-3 $s --set A_scaling=0 --set update_bf16=false --set policy_steps=1 --set pi_lr=1e-3 &
  [ $s -gt 1 ] && job pilr1e-3 $s --set pi_lr=1e-3
  wait
done
echo done > /tmp/pi26/DONE4
