# The paper's co-training setup (DexWild, RSS 2025, table of hyperparameters) for one task:
# diffusion policy, ViT-B/16 at 224 px, chunk 48, batch 256, 70000 steps, robot:human 1:2.
#   one GPU:   dexwild train --config configs/train/spray_bottle.yaml
#   8 GPUs:    torchrun --standalone --nproc_per_node 8 -m app.train --config configs/train/spray_bottle.yaml
# batch_size is per GPU: with 8 GPUs set it to 32 for the paper's 256 in all.
out: ../../runs/spray_bottle
steps: 70000
seed: 0
device: auto                      # CUDA when there is one (bf16 autocast there)
bf16: true
checkpoint_every: 5000
keep_checkpoints: 3
log_every: 50
data:
  datasets:
    - {path: ../../server-store/datasets/robot-right.zarr, weight: 1}
    - {path: ../../server-store/datasets/human-right.zarr, weight: 2}
  batch_size: 256
  action_horizon: 48
  proprio_horizon: 1
  image_size: 224
  num_workers: 8
  augmentation: {enabled: true, crop_ratio: 0.95, brightness: 0.3, contrast: 0.4, saturation: 0.5, hue: 0.08}
policy:
  kind: diffusion
  horizon: 48
  encoder:
    model: vit_base_patch16_224
    image_size: 224
    weights: null                 # a local timm state dict (e.g. ../../weights/vit_base_patch16_224.pth); nothing is downloaded
  diffusion:
    down_dims: [256, 512, 1024]
    kernel_size: 3
    n_groups: 8
    dropout: 0.1
    train_steps: 100
    eval_steps: 16
optimizer:
  lr: 3.0e-4
  betas: [0.95, 0.999]
  weight_decay: 1.0e-6
  warmup_steps: 2000
  schedule: cosine
  grad_clip_norm: 1.0
ema: {enabled: true, power: 0.75, max_decay: 0.9999}
validation:
  holdout: 0.1
  every: 2500
  max_batches: 8
  sample_batches: 2
  num_workers: 2
