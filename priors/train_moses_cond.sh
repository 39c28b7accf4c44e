#!/usr/bin/env bash
# Rebuild the shipped conditional prior, priors/moses-cond (figures: its README.md).
#
#   bash priors/train_moses_cond.sh [path/to/moses_train.csv.gz]
#
# 1. A scored dataset of the same molecules as priors/moses (the first 520,000 of the MOSES
#    train split, the embedded default corpus left out): QED, SA, logP and TPSA, terminal
#    rewards (only the final molecules are scored, so the build takes minutes, not hours).
# 2. The return-free prior fine-tuned on it with each objective masked at random
#    (--objective_dropout 0.5: every subset of the four equally likely, the empty one being
#    the unconditional model), so that one model conditions on any subset of them.
# 3. Stage 2 (STAGE=2): stage 1's model (runs/prior-cond) trained on as many again, the next
#    520,000 molecules of MOSES train (--skip_molecules 520000), 6,000 steps, into
#    runs/prior-cond2.
# Resumable: rerun with RESUME=1 to continue from the newest checkpoint of the stage's run.
set -euo pipefail
cd "$(dirname "$0")/.."
MOSES=${1:-../shared/data/moses_train.csv.gz}
MINUTES=${PRIOR_MINUTES:-55}
STAGE=${STAGE:-1}
if [ "$STAGE" = 1 ]; then
  DATA=data/moses-cond-traj SKIP=0 INIT=priors/moses OUT=runs/prior-cond STEPS=10000
else
  DATA=data/moses-cond2-traj SKIP=520000 INIT=runs/prior-cond OUT=runs/prior-cond2 STEPS=6000
fi
STEPS=${PRIOR_STEPS:-$STEPS}
if [ ! -d "$DATA" ]; then
  python data/build_dataset.py --input "$MOSES" --objective qed,sa,logp,tpsa \
    --rewards terminal --out "$DATA" --exclude data/default_corpus.smi.gz \
    --skip_molecules "$SKIP" --max_molecules 520000 --workers 2 --no_progress
fi
resume=()
if [ "${RESUME:-0}" = 1 ]; then resume=(--resume_from_checkpoint last); fi
mkdir -p runs
python train.py --dataset "$DATA" --init_from "$INIT" --objective_dropout 0.5 \
  --return_dropout 0 --dropout 0 --calibrate_rollouts 0 --max_steps "$STEPS" \
  --max_minutes "$MINUTES" --learning_rate 3e-4 --eval_steps 1000 --save_steps 1000 \
  --save_total_limit 2 --eval_episodes 2000 --logging_steps 100 --report_to none \
  --disable_tqdm true --seed 0 --output_dir "$OUT" "${resume[@]}"
if [ "$STAGE" != 1 ]; then  # both stages' molecules: short hashes keep the record under 5 MB
  python -c "import sys; from dt.data.dataset import shorten_training_molecules as s; s(sys.argv[1])" "$OUT"
fi
