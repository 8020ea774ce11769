# LIBERO reference (paper appendix B): frozen V-JEPA 2.1 ViT-L, T5-XXL, two 224 px views, chunk 32,
# 21,360 steps at global batch 128 (16 per device; on fewer than 8 devices the trainer accumulates batches:
# 8 on one GPU, 1 with --config configs/trainer/ddp_8gpu.yaml).
# Data root: $VJEPA_WAM_DATA/libero (shards written by `vjepa-wam-prep libero-hdf5` or `lerobot --preset libero`).
seed_everything: 7
trainer:
  max_steps: 21360
  precision: bf16-mixed
  gradient_clip_val: 1.0
  log_every_n_steps: 50
  val_check_interval: 2136
  check_val_every_n_epoch: null
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args: {save_dir: runs, name: libero, default_hp_metric: false}
  callbacks:
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args: {logging_interval: step}
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args: {every_n_train_steps: 2136, save_last: true, save_top_k: -1}
    - class_path: vjepa_wam.callbacks.TrainingTelemetry
    - class_path: vjepa_wam.callbacks.LatentMaps
model:
  class_path: vjepa_wam.modules.WorldActionTraining
  init_args:
    wam:
      encoder: vjepa2_1_vitl16
      encoder_weights: null          # path to vjepa2_1_vitl_dist_vitG_384.pt
      image_size: 224
      text_encoder: t5_v1_1_xxl
      text_encoder_path: null        # local T5 v1.1 XXL directory or hub id
      views: [agentview, wrist]
      context_tubelets: 1
      future_tubelets: 4
      state_dim: 8
      action_dim: 7
      chunk: 32
      euler_steps: 10
      predictor: {depth: 24, dim: 1024, heads: 16, head_dim: 64, mlp_ratio: 4.0, cond_heads: 16, future_queries: true}
      expert: {depth: 24, dim: 512, heads: 16, head_dim: 64, cond_heads: 8, mlp_hidden: 2048}
    lambda_future: 1.0
    optimizer:
      class_path: torch.optim.AdamW
      init_args: {lr: 1.0e-4, betas: [0.9, 0.95], weight_decay: 0.01}
    warmup_fraction: 0.05
data:
  class_path: vjepa_wam.data.datamodules.JointDataModule
  init_args:
    root: ${VJEPA_WAM_DATA}/libero
    latents: online                # or cached, after `vjepa-wam-prep latents --encoder vjepa2_1_vitl16`
    # encoder, weights, image size, text encoder, views and chunk follow the model section (argument links)
    clip_offsets: [-4, 0, 4, 8, 12, 16, 20, 24, 28, 32]
    batch_size: 16
    global_batch_size: 128
    num_workers: 8
    shuffle_buffer: 2048
    samples_per_epoch: 273280      # 10 epochs of 2136 steps x 128
    normalization: quantile
