# DROID predictor-only pretraining (paper appendix E): two 256 px views (one exterior + wrist), 15 Hz -> 5 Hz,
# 1 context + 4 future tubelets, 100,000 steps at global batch 192 (24 per device, accumulated on fewer than 8),
# 5,000 warm-up, bf16.
seed_everything: 7
trainer:
  max_steps: 100000
  precision: bf16-mixed
  gradient_clip_val: 1.0
  log_every_n_steps: 50
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args: {save_dir: runs, name: pretrain_droid, default_hp_metric: false}
  callbacks:
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args: {logging_interval: step}
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args: {every_n_train_steps: 5000, save_last: true}
model:
  class_path: vjepa_wam.modules.PredictorPretraining
  init_args:
    wam:
      encoder: vjepa2_1_vitl16
      image_size: 256
      text_encoder: t5_v1_1_xxl
      views: [exterior_1_left, wrist_left]
      context_tubelets: 1
      future_tubelets: 4
      state_dim: 8
      predictor: {depth: 24, dim: 1024, heads: 16, head_dim: 64, cond_heads: 16, future_queries: true}
    warmup_steps: 5000
    optimizer:
      class_path: torch.optim.AdamW
      init_args: {lr: 1.0e-4, betas: [0.9, 0.95], weight_decay: 0.01}
data:
  class_path: vjepa_wam.data.datamodules.PretrainDataModule
  init_args:
    root: ${VJEPA_WAM_DATA}/droid          # `vjepa-wam-prep lerobot --preset droid`
    latents: online                        # augmentation (crop + rotation) needs online latents
    augment: true
    clip_offsets: [-3, 0, 3, 6, 9, 12, 15, 18, 21, 24]   # 15 Hz source, 5 Hz clips
    decision_stride: 3
    batch_size: 24
    global_batch_size: 192
    num_workers: 8
    shuffle_buffer: 4096
    samples_per_epoch: 19200000
