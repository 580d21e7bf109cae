#!/bin/sh
flock /work/runs/cpu2.lock sh /tmp/h23_q1.sh
flock /work/runs/cpu2.lock sh /tmp/h23_q2.sh
echo "QUEUE DONE $(date +%T)" >> /work/wt_h23/docs/results/census/issue23/progress.log
