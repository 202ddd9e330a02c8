#!/bin/bash
BIN=/tmp/pi26/bin/fowm-agent
ev() { d=$1; [ -f $d/eval_h1-near0.05-40.csv ] && return; OMP_NUM_THREADS=1 $BIN eval --checkpoint $d/checkpoint.safetensors --episodes 40 --set horizon=1 --set prior_std=0.05 --set iterations=1 --set min_std=0.05 --csv $d/eval_h1-near0.05-40.csv > $d/evalnear.log 2>&1; }
cd /tmp/pi26
ds=(default-s* beta0-s* fp32-s* beta0-fp32-s* pi1-s* beta0-fp32-pi1-s*)
ds=($(ls -d */ | tr -d / | grep -- "-s[0-9]$"))
for ((i=0;i<${#ds[@]};i+=2)); do ev ${ds[i]} & [ -n "${ds[i+1]}" ] && ev ${ds[i+1]}; wait; done
echo done > /tmp/pi26/DONE3
