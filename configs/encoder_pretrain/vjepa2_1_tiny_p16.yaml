# Encoder pretraining of vjepa2_1_tiny_p16 on the simulator video corpus:
# V-JEPA 2.1 masked latent prediction (hierarchical targets, dense loss, image steps).
# run by `make encoder-pretrain` (python -m experiments.encoder_pretrain), which resumes from the TimeBudget's last.ckpt.
seed_everything: 0
trainer:
  accelerator: cpu
  devices: 1
  precision: 32-true
  max_steps: 100000  # a bound only: TimeBudget ends the run, and the schedules follow its spent share
  log_every_n_steps: 25
  enable_progress_bar: false
  enable_checkpointing: false
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args: {save_dir: results/pretrain/runs, name: vjepa2_1_tiny_p16, default_hp_metric: false}
  callbacks:
    - class_path: vjepa_wam.callbacks.TimeBudget
      init_args: {seconds: 900, dirpath: results/pretrain/vjepa2_1_tiny_p16, every_n_steps: 100}  # the driver sets seconds and dirpath
model:
  class_path: experiments.pretraining.module.EncoderPretraining
  init_args:
    objective: jepa
    encoder: vjepa2_1_tiny_p16
    lr: 1.0e-3
    weight_decay: 0.04
    warmup_fraction: 0.1
data:
  class_path: experiments.pretraining.corpus.VideoCorpusDataModule
  init_args: {root: results/pretrain/corpus, clip_frames: 8, clip_stride: 2, batch_size: 32}
