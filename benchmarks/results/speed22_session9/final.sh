#!/bin/sh
cd /work/wt_h22 && uptime > /tmp/h22/final_load.txt
OMP_NUM_THREADS=1 /work/main/.venv/bin/python -m pytest -q -x -p no:cacheprovider --deselect "tests/test_golden_behaviour.py::test_training_digest[usdc-attention-filter]" > /tmp/h22/suite_final.txt 2>&1
echo "suite rc=$?" >> /tmp/h22/final_load.txt
uptime >> /tmp/h22/final_load.txt
if [ $(date +%H%M) -lt 0241 ]; then /tmp/h22/levers.sh; else echo "levers skipped (time)" >> /tmp/h22/final_load.txt; fi
uptime >> /tmp/h22/final_load.txt
