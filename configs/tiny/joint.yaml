# Tiny joint world-action training (cached latents of the tiny encoder).  Transfer a tiny pretrained predictor:
#   vjepa-wam fit --config configs/tiny/joint.yaml --ckpt_path runs/tiny_pretrain/version_0/checkpoints/last.ckpt
seed_everything: 7
trainer:
  accelerator: cpu
  devices: 1
  max_steps: 4
  log_every_n_steps: 1
  enable_progress_bar: false
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args: {save_dir: runs, name: tiny_joint, default_hp_metric: false}
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args: {save_last: true, every_n_train_steps: 2, save_top_k: -1}
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args: {logging_interval: step}
    - class_path: vjepa_wam.callbacks.TrainingTelemetry
      init_args: {every_n_steps: 1}
    - class_path: vjepa_wam.callbacks.LatentMaps
model:
  class_path: vjepa_wam.modules.WorldActionTraining
  init_args:
    wam:
      encoder: vjepa2_1_tiny
      text_encoder: tiny_text
      views: [agentview, wrist]
      state_dim: 8
      action_dim: 7
      chunk: 16
      predictor: {depth: 2, dim: 64, heads: 4, head_dim: 16, mlp_ratio: 2.0, cond_heads: 4}
      expert: {depth: 2, dim: 32, heads: 4, head_dim: 16, cond_heads: 2, mlp_hidden: 64, time_embed_dim: 32}
      euler_steps: 4
    optimizer:
      class_path: torch.optim.AdamW
      init_args: {lr: 1.0e-3, betas: [0.9, 0.95], weight_decay: 0.01}
    latent_map_every_n_steps: 2
data:
  class_path: data_prep.testing.TinySyntheticDataModule
  init_args:
    root: data/tiny/root
    latents: cached
    decision_stride: 4
    batch_size: 2
    num_workers: 0
    shuffle_buffer: 8
    samples_per_epoch: 8
