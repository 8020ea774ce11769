# Real-world bimanual setup (paper appendix C): four 256 px views, chunk 32, 16-d joint+gripper actions,
# global batch 64 (8 per device), 60k (Table Cleanup) or 40k (Saucer Racking) steps.  Initialize from the
# DROID-pretrained predictor with --ckpt_path (the 16-d state projection and the four view embeddings start fresh;
# map cameras with model.init_args.view_map to reuse the pretrained view embeddings).
seed_everything: 7
trainer:
  max_steps: 60000
  precision: bf16-mixed
  gradient_clip_val: 1.0
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args: {save_dir: runs, name: realworld, default_hp_metric: false}
model:
  class_path: vjepa_wam.modules.WorldActionTraining
  init_args:
    wam:
      encoder: vjepa2_1_vitl16
      image_size: 256
      text_encoder: t5_v1_1_xxl
      views: [head, left_wrist, right_wrist, third_person]
      context_tubelets: 1
      future_tubelets: 4
      state_dim: 16
      action_dim: 16
      chunk: 32
      predictor: {depth: 24, dim: 1024, heads: 16, head_dim: 64, cond_heads: 16}
      expert: {depth: 24, dim: 512, heads: 16, head_dim: 64, cond_heads: 8, mlp_hidden: 2048}
data:
  class_path: vjepa_wam.data.datamodules.JointDataModule
  init_args:
    root: ${VJEPA_WAM_DATA}/realworld
    latents: online
    clip_offsets: [-4, 0, 4, 8, 12, 16, 20, 24, 28, 32]
    batch_size: 8
    global_batch_size: 64
    num_workers: 8
    samples_per_epoch: 640000
