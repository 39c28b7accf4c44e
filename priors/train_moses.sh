#!/usr/bin/env bash
# Rebuild the shipped MOSES prior, priors/moses (see priors/moses/README.md for the figures).
#
#   bash priors/train_moses.sh [path/to/moses_train.csv.gz]
#
# 1. A return-free dataset (states and actions only) from the first 520,000 molecules of the
#    MOSES train split, with the embedded default corpus left out (so that the main job's
#    molecules stay unseen by the prior).
# 2. Two model sizes trained side by side for the same wall time, one CPU thread each
#    (equal compute): 4 x 128 (the default size) and 6 x 192. The one with the lower
#    validation loss is shipped (copied to priors/moses with its card; see priors/card.py).
set -euo pipefail
cd "$(dirname "$0")/.."
MOSES=${1:-../shared/data/moses_train.csv.gz}
MINUTES=${PRIOR_MINUTES:-80}
DATA=data/moses-prior-traj
if [ ! -d "$DATA" ]; then
  python data/build_dataset.py --input "$MOSES" --objective none --out "$DATA" \
    --exclude data/default_corpus.smi.gz --max_molecules 520000 --workers 2
fi
common=(--dataset "$DATA" --init_from none --dropout 0
        --eval_steps 1000 --save_steps 1000 --save_total_limit 2 --eval_episodes 2000
        --logging_steps 100 --max_minutes "$MINUTES" --report_to none --disable_tqdm true
        --seed 0)
mkdir -p runs
OMP_NUM_THREADS=1 nohup python train.py "${common[@]}" --output_dir runs/prior-4x128 \
  --hidden_size 128 --n_layer 4 --n_head 4 --max_steps 12000 --learning_rate 6e-4 \
  > runs/prior-4x128.log 2>&1 &
sleep 240  # let the first load the dataset (and fill the datasets cache) alone
OMP_NUM_THREADS=1 nohup python train.py "${common[@]}" --output_dir runs/prior-6x192 \
  --hidden_size 192 --n_layer 6 --n_head 6 --max_steps 5000 --learning_rate 5e-4 \
  > runs/prior-6x192.log 2>&1 &
wait
