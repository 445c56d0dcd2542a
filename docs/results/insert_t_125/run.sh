#!/usr/bin/env bash
# the #19 comparison at this machine's scale (resumable: rerun the same command)
cd "$(dirname "$0")/../../.."
exec .venv/bin/htd results --out results/insert_t_125 --demos 125 --collect-seed 0 --steps 8000 \
  --eval-episodes 20 --jobs 2 --eval-jobs 2 --select 4 --select-episodes 10 --in-process \
  --bus rendezvous=tcp/127.0.0.1:7520 \
  --train-set batch_size=16 --train-set lr=3e-4 --train-set lr_backbone=3e-4 --train-set warmup_steps=300 \
  --train-set cpu_threads=1 --train-set num_workers=1 --train-set val_every=500 \
  --train-set log_every=50 --train-set progress=false --train-set augment_shift=3 \
  --train-set model.backbone=cnn \
  --train-set model.horizon=30 --train-set model.d_model=64 --train-set model.n_heads=8 --train-set model.d_ffn=128 \
  --train-set model.enc_layers=2 --train-set model.dec_layers=2 --train-set 'model.image_hw=[48,64]' \
  --eval-set policy.execution=ensemble "$@"
