#!/bin/sh
# census.sh WORKTREE OUTDIR SEED N NAME ARGS... : one census run, JSON + log
WT=$1; OUT=$2; SEED=$3; N=$4; NAME=$5; shift 5
mkdir -p $OUT
cd $WT && OMP_NUM_THREADS=1 /work/main/.venv/bin/python -m benchmarks.collision_census "$@" --episodes $N --seed $SEED --out $OUT/$NAME.json > $OUT/$NAME.log 2>&1
echo "$NAME rc=$? $(date +%T)" >> $OUT/progress.log
