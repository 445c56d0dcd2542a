#!/usr/bin/env bash
# the comparison as run for docs/results.md (resumable: rerun the same command)
exec .venv/bin/htd results --out results/insert_t --demos 40 --collect-seed 0 --steps 1000 --eval-episodes 20 --jobs 2 --eval-jobs 2 \
  --train-set batch_size=16 --train-set lr=3e-4 --train-set lr_backbone=1e-4 --train-set warmup_steps=100 \
  --train-set cpu_threads=1 --train-set num_workers=1 --train-set val_every=500 --train-set ckpt_every=500 \
  --train-set log_every=50 --train-set progress=false \
  --train-set model.horizon=30 --train-set model.d_model=64 --train-set model.n_heads=8 --train-set model.d_ffn=128 \
  --train-set model.enc_layers=2 --train-set model.dec_layers=2 --train-set 'model.image_hw=[48,64]' \
  --eval-set policy.execution=ensemble "$@"
