# LIBERO at CPU scale (`make libero-cpu`, python -m experiments.libero_cpu; docs/libero_cpu.md).  Composed onto the
# LIBERO reference: `vjepa-wam fit --config configs/libero.yaml --config configs/libero_cpu.yaml`.  The protocol
# (two views agentview + wrist, 8-d state, 7-d actions, chunk 32 with 16 executed, clip offsets, quantile
# normalization, the LIBERO suite's seed 7 / 10 settling steps / max steps / success flag) is libero.yaml's; what
# changes is only what a CPU forces: the frozen encoder (the tiny V-JEPA 2.1-architecture encoder pretrained here,
# 4 x 4 tokens per 64 px frame, instead of ViT-L at 224 px), the text encoder (MiniLM instead of T5-XXL), the width
# and depth of predictor and expert, batch size, learning rate and step count, float32 on one CPU, and a 64 px
# render (the data's size) instead of 256 px.  Data root: written by the pipeline.
trainer:
  accelerator: cpu
  devices: 1
  precision: 32-true
  max_steps: 3000
  log_every_n_steps: 25
  enable_progress_bar: false
  val_check_interval: 1000
  num_sanity_val_steps: 0
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args: {save_dir: results/libero_cpu/runs, name: libero_cpu, default_hp_metric: false}
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args: {save_last: true, save_top_k: 0, every_n_train_steps: 250}  # resumable every 250 steps
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args: {logging_interval: step}
    - class_path: vjepa_wam.callbacks.TrainingTelemetry
      init_args: {every_n_steps: 25}
    - class_path: vjepa_wam.callbacks.RolloutEvaluation
      init_args:
        suite: libero_object
        tasks: ["0", "5"]
        episodes_per_task: 50        # the protocol's 50 fixed init states per task
        env_kwargs: {image_size: 64} # render at the data's size (protocol: 256, resized to 224)
        num_workers: 2                # two simulators on the two cores; the policy answers both
        video_episodes: 2
model:
  init_args:
    wam:
      encoder: vjepa2_1_tiny_p16_sim
      image_size: 64
      text_encoder: minilm_l6
      predictor: {depth: 3, dim: 96, heads: 4, head_dim: 24, mlp_ratio: 4.0, cond_heads: 4, future_queries: true}
      expert: {depth: 3, dim: 64, heads: 4, head_dim: 24, cond_heads: 2, mlp_hidden: 256, time_embed_dim: 64}
    optimizer:
      class_path: torch.optim.AdamW
      init_args: {lr: 2.0e-3, betas: [0.9, 0.95], weight_decay: 0.01}
    latent_map_every_n_steps: 0
data:
  init_args:
    root: results/libero_cpu/data
    latents: cached
    batch_size: 32
    global_batch_size: 32
    num_workers: 1
    shuffle_buffer: 1024
    samples_per_epoch: 8000
    val_fraction: 0.05
