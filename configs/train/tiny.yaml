# A tiny diffusion policy that trains on a CPU in minutes: for tests and the demo.
#   dexwild train --config configs/train/tiny.yaml [--resume] [--max-steps N]
# Relative paths are relative to this file's folder: the datasets are those `dexwild process` writes
# into <repo>/server-store (configs/server.yaml), the run goes to <repo>/runs/tiny.
out: ../../runs/tiny
steps: 200
seed: 0
device: cpu
checkpoint_every: 50
keep_checkpoints: 2
log_every: 10
data:
  datasets:
    - {path: ../../server-store/datasets/robot-right.zarr, weight: 1}
    - {path: ../../server-store/datasets/human-right.zarr, weight: 2}   # robot:human 1:2
  batch_size: 8
  action_horizon: 16
  image_size: 64
  num_workers: 1
  augmentation: {enabled: true}
policy:
  kind: diffusion
  horizon: 16                     # = data.action_horizon
  encoder:                        # the tiny preset (PolicyConfig.tiny()) at 64 px
    model: vit_tiny_patch16_224
    image_size: 64                # = data.image_size
    patch_size: 16
    embed_dim: 64
    depth: 2
    num_heads: 2
    state_embed_dim: 32
  diffusion:
    down_dims: [64, 128, 256]
    diffusion_step_embed_dim: 32
  act:
    dim: 64
    heads: 4
    enc_layers: 2
    dec_layers: 2
    cvae_layers: 2
    ff_dim: 128
    latent_dim: 8
optimizer:
  lr: 3.0e-4
  warmup_steps: 10
ema: {enabled: true}
validation:
  holdout: 0.5                    # the simulated stores are small: hold out half the episodes
  every: 100
  max_batches: 4
  sample_batches: 1
  num_workers: 0
