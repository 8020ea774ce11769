# RoboCasa-GR1 reference: one 224 px egocentric view, chunk 16, 29-d arm/hand/waist actions,
# 50,000 steps at global batch 256 (32 per device).  Offsets -4, 0, 4, 8, 12, 16 at 20 Hz (1 context + 2 future
# tubelets).  Initialize from the DROID-pretrained predictor with --ckpt_path (the 29-d state projection and the
# ego view embedding start fresh).
seed_everything: 7
trainer:
  max_steps: 50000
  precision: bf16-mixed
  gradient_clip_val: 1.0
  log_every_n_steps: 50
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args: {save_dir: runs, name: robocasa_gr1, default_hp_metric: false}
model:
  class_path: vjepa_wam.modules.WorldActionTraining
  init_args:
    wam:
      encoder: vjepa2_1_vitl16
      image_size: 224
      text_encoder: t5_v1_1_xxl
      views: [ego_view]
      context_tubelets: 1
      future_tubelets: 2
      state_dim: 29
      action_dim: 29
      chunk: 16
      predictor: {depth: 24, dim: 1024, heads: 16, head_dim: 64, cond_heads: 16}
      expert: {depth: 24, dim: 512, heads: 16, head_dim: 64, cond_heads: 8, mlp_hidden: 2048}
data:
  class_path: vjepa_wam.data.datamodules.JointDataModule
  init_args:
    root: ${VJEPA_WAM_DATA}/robocasa_gr1
    latents: online
    clip_offsets: [-4, 0, 4, 8, 12, 16]
    batch_size: 32
    global_batch_size: 256
    num_workers: 8
    shuffle_buffer: 4096
    samples_per_epoch: 1280000
    normalization: minmax
