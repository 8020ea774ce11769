# Tiny predictor-only pretraining on a synthetic LIBERO-layout dataset written on first use under data/tiny
# (online-latent mode: the frozen tiny encoder runs in the module).  A few CPU steps.
seed_everything: 7
trainer:
  accelerator: cpu
  devices: 1
  max_steps: 4
  log_every_n_steps: 1
  enable_progress_bar: false
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args: {save_dir: runs, name: tiny_pretrain, default_hp_metric: false}
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args: {save_last: true, every_n_train_steps: 2, save_top_k: -1}
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args: {logging_interval: step}
    - class_path: vjepa_wam.callbacks.TrainingTelemetry
      init_args: {every_n_steps: 1}
    - class_path: vjepa_wam.callbacks.LatentMaps
model:
  class_path: vjepa_wam.modules.PredictorPretraining
  init_args:
    wam:
      encoder: vjepa2_1_tiny
      text_encoder: tiny_text
      views: [agentview, wrist]
      state_dim: 8
      predictor: {depth: 2, dim: 64, heads: 4, head_dim: 16, mlp_ratio: 2.0, cond_heads: 4}
    latent_map_every_n_steps: 2
data:
  class_path: data_prep.testing.TinySyntheticDataModule
  init_args:
    root: data/tiny/root
    latents: online
    decision_stride: 4
    batch_size: 2
    num_workers: 0
    shuffle_buffer: 8
    samples_per_epoch: 8
    with_actions: false
