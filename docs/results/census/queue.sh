#!/bin/sh
# queue.sh WORKTREE OUTDIR : runs the jobs listed in OUTDIR/jobs.txt (NAME ARGS...), skipping ones whose JSON exists
WT=$1; OUT=$2
while read NAME ARGS; do
  [ -f $OUT/$NAME.json ] && continue
  /work/runs/census.sh $WT $OUT 20000 200 $NAME $ARGS
done < $OUT/jobs.txt
echo "QUEUE DONE $(date +%T)" >> $OUT/progress.log
