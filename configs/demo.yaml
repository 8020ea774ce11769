# The embedded default (`make demo`): the two-cube reach task of vjepa_wam/sim/demo.py, trained and evaluated on a
# CPU.  Frozen encoder: the seeded V-JEPA 2.1-architecture tiny encoder with 16 px patches, 4 x 4 latent tokens per
# 64 px frame (swap in real weights with --model.init_args.encoder vjepa2_1_vitl16
# --model.init_args.encoder_weights PATH: the data section follows the model's);
# text: the offline MiniLM.  Data root written by `make demo` (python -m experiments.demo).
seed_everything: 7
trainer:
  accelerator: cpu
  devices: 1
  precision: 32-true
  max_steps: 2800
  gradient_clip_val: 1.0
  log_every_n_steps: 25
  enable_progress_bar: false
  check_val_every_n_epoch: null
  val_check_interval: 500
  num_sanity_val_steps: 0
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args: {save_dir: results/demo/runs, name: demo, default_hp_metric: false}
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args: {save_last: true, save_top_k: 0}
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args: {logging_interval: step}
    - class_path: vjepa_wam.callbacks.TrainingTelemetry
      init_args: {every_n_steps: 25}
    - class_path: vjepa_wam.callbacks.LatentMaps
    - class_path: vjepa_wam.callbacks.RolloutEvaluation
      init_args:
        suite: demo
        episodes_per_task: 24          # 2 instructions x 24 = 48 episodes (standard error about 0.05 at 0.85)
        env_kwargs: {exec_steps: 4}    # replan every 4 of the 16 predicted steps
        num_workers: 2
        video_episodes: 2
        control: {mode: sync_te, ensemble_decay: 0.1}   # ACT-style ensembling of the overlapping chunks (docs/control.md)
model:
  class_path: vjepa_wam.modules.WorldActionTraining
  init_args:
    wam:
      encoder: vjepa2_1_tiny_p16
      text_encoder: minilm_l6
      views: [agentview]
      context_tubelets: 1
      future_tubelets: 2
      state_dim: 8
      action_dim: 7
      chunk: 16
      euler_steps: 10
      predictor: {depth: 3, dim: 96, heads: 4, head_dim: 24, mlp_ratio: 4.0, cond_heads: 4}
      expert: {depth: 3, dim: 64, heads: 4, head_dim: 24, cond_heads: 2, mlp_hidden: 256, time_embed_dim: 64}
    optimizer:
      class_path: torch.optim.AdamW
      init_args: {lr: 2.0e-3, betas: [0.9, 0.95], weight_decay: 0.01, fused: true}   # fused: one kernel per step on a CPU
    warmup_fraction: 0.05
    latent_map_every_n_steps: 250
data:
  class_path: vjepa_wam.data.datamodules.JointDataModule
  init_args:
    root: results/demo/data
    latents: cached
    clip_offsets: [-4, 0, 4, 8, 12, 16]
    batch_size: 32
    num_workers: 1                   # loads batches beside the step: the same batches as in-process
    shuffle_buffer: 1024
    samples_per_epoch: 8000
    val_fraction: 0.05
    normalization: quantile
