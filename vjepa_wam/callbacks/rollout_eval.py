"""Closed-loop rollout evaluation as a Lightning callback (the only Lightning-aware file of the sim stack).

At the configured cadence (every N epochs and/or steps, never in the sanity check) and on
``validate``/``test``, every rank asks the LightningModule for ``pl_module.rollout_policy(noise_seed=...)`` (a
:class:`vjepa_wam.sim.Policy`) and runs :func:`vjepa_wam.sim.run_evaluation` on its share of the suite's episodes
(rank r of W: the r-th of W contiguous blocks, ``vjepa_wam.sim.evaluate.shard_episodes``; the per-episode noise
seeding makes every outcome independent of the split); the records are gathered on rank 0, which logs
``rollout/success`` (pooled), ``rollout/<suite>/success``, ``rollout/<suite>/<task>/success`` and
``rollout/category/<category>/success`` through torchmetrics (policy outcomes only; a shift suite such as
``demo_shift`` adds ``rollout/shift/{in_distribution,pooled,<category>,<category>/level_<n>}/success``:
``vjepa_wam.sim.shift``) and ``rollout/lost`` (episodes the simulator lost on every attempt, see
``vjepa_wam.sim.evaluate``), a few rollout videos as animated images (``rollout/video/<episode>``), and writes
``episodes.jsonl`` + ``results.json`` (+ videos, worker logs) under ``<trainer.log_dir>/rollouts/<global step>/``
(with W > 1 ranks each rank's own results, worker logs and videos go to ``rank<r>-of-<W>/`` there, so a rerun with
as many ranks resumes each share).  The gather runs in a gloo process group of its own whose collectives wait up to
``wait_s``: a rank that has finished its share waits there (a CPU socket wait, no GPU collective pending) for the
slowest one, however long the process group of the training strategy would wait.  Each rank's simulator workers
run on that rank's share of the node's CPUs (when the ranks are not pinned already).  The renders are compared
with the frame size of the training data (the datamodule's manifest), with a warning when they differ.

Videos go to TensorBoard as GIF image summaries, which is what ``SummaryWriter.add_video`` writes, without
its moviepy 1.x dependency (moviepy 2 removed the ``moviepy.editor`` module it imports).
"""

from __future__ import annotations

import io
import json
import os
import re
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from datetime import timedelta
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch
from lightning.pytorch.trainer.states import TrainerFn

from vjepa_wam.control import ControlConfig
from vjepa_wam.core.io import write_text_atomic
from vjepa_wam.core.settings import COUNT, POSITIVE_INT, Free, Nested, Range, check_settings
from vjepa_wam.sim import EvalSummary, list_episodes, run_evaluation, shard_episodes, summarize
from vjepa_wam.sim.base import EpisodeSpec
from vjepa_wam.sim.evaluate import train_frame_sizes
from vjepa_wam.sim.results import is_lost, latest_records
from vjepa_wam.sim.shift import shift_scalars, shift_tables

VIDEO_FPS = 10


def _tag(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_./-]+", "_", text)


def success_metrics(summary: EvalSummary) -> dict[str, torch.Tensor]:
    """TensorBoard tag -> success rate, each a torchmetrics mean over the episodes' success flags."""
    from torchmetrics.aggregation import MeanMetric

    groups: dict[str, list[float]] = {"rollout/success": []}
    for record in summary.records:
        if is_lost(record):
            continue  # no policy outcome: counted by rollout/lost
        value = float(record["success"])
        groups["rollout/success"].append(value)
        groups.setdefault(_tag(f"rollout/{record['suite']}/success"), []).append(value)
        groups.setdefault(_tag(f"rollout/{record['suite']}/{record['task']}/success"), []).append(value)
        if record.get("category"):
            groups.setdefault(_tag(f"rollout/category/{record['category']}/success"), []).append(value)
    metrics = {}
    for tag, values in groups.items():
        metric = MeanMetric(sync_on_compute=False)  # rank 0 holds every rank's records: never all-reduce
        metric.update(torch.tensor(values, dtype=torch.float32))
        metrics[tag] = metric.compute()
    metrics["rollout/lost"] = torch.tensor(float(summary.lost))
    return metrics


def gif_summary(tag: str, frames_THWC: np.ndarray, fps: int = VIDEO_FPS) -> Any:
    """A TensorBoard image summary holding an animated GIF of uint8 RGB frames."""
    from PIL import Image
    from tensorboard.compat.proto.summary_pb2 import Summary

    images = [Image.fromarray(np.ascontiguousarray(frame)) for frame in frames_THWC]
    buffer = io.BytesIO()
    images[0].save(buffer, format="GIF", save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
    height, width = frames_THWC.shape[1:3]
    image = Summary.Image(height=height, width=width, colorspace=3, encoded_image_string=buffer.getvalue())
    return Summary(value=[Summary.Value(tag=tag, image=image)])


class RolloutEvaluation(L.Callback):
    """Evaluates the policy of the LightningModule in simulation.

    Args:
        suite: registered suite name (``demo``, ``libero_spatial``, ``libero``, ``libero_plus``, ``robocasa_gr1``).
        env_kwargs: constructor arguments of the suite's simulator (e.g. ``{"max_steps": 100}``).
        episodes_per_task: episodes per task (None: the suite's protocol).
        tasks: task indices or names (None: all tasks of the suite).
        every_n_epochs: evaluate after every N training epochs (None: never during fit by epochs).
        every_n_steps: evaluate every N optimizer steps (None: never during fit by steps).
        num_workers: simulator subprocesses.
        video_episodes: episodes whose rollout videos are logged.
        timeout_s: seconds a worker may take to answer one message before its episode is lost (and retried).
        retries: runs again of an episode lost to the simulator (worker crash, timeout) before it is recorded as
            lost; lost episodes never count as policy failures.
        python: interpreter for the workers (None: the trainer's).
        suite_kwargs: options of the suite's episode listing (e.g. LIBERO-Plus ``categories``, demo ``first_seed``).
        control: how chunks are executed (``vjepa_wam.control.ControlConfig``: ``mode`` sync | sync_te | async |
            async_te | rtc, ``delay_steps`` or ``latency_ms``, ``ensemble_decay``, ``one_euro``, ``max_guidance``);
            None: ``sync``, the newest chunk only.
        noise_seed: seed of the policy's per-episode flow noise (``vjepa_wam.policy.EpisodeNoise``): the same
            checkpoint gives the same rollouts; another seed re-rolls them.  None: torch's global generator.
        policy_url: evaluate the policy served at ``ws://HOST:PORT`` (``vjepa-wam serve``) instead of the module's;
            the noise travels with each request, so the rollouts equal the in-process ones.
        policy_api_key: the served policy's API key (default: ``$VJEPA_WAM_API_KEY``).
        wait_s: with several ranks, how long a rank that has finished its episodes waits for the others (the gather's
            gloo timeout); past it the run fails with the gloo timeout error rather than hanging.
    """

    _EVERY = Range(lo=1, integer=True, optional=True, why="null: never")
    SETTINGS = {
        "suite": Free("a registered suite: the registry refuses an unknown name"),
        "env_kwargs": Free("the simulator's constructor arguments: its class refuses an unknown one"),
        "episodes_per_task": Range(lo=1, integer=True, optional=True, why="null: the suite's protocol"),
        "tasks": Free("task indices or names: the suite refuses an unknown one"),
        "every_n_epochs": _EVERY, "every_n_steps": _EVERY, "num_workers": POSITIVE_INT, "video_episodes": COUNT,
        "timeout_s": Range(lo=0, lo_open=True), "python": Free("an interpreter path: the workers start with it"),
        "suite_kwargs": Free("the suite's listing options: the suite refuses an unknown one"),
        "control": Nested(ControlConfig),
        "noise_seed": Range(lo=0, integer=True, optional=True, why="null: torch's global generator"),
        "policy_url": Free("a ws://HOST:PORT address, connected to at the first evaluation"),
        "policy_api_key": Free("an API key, sent as it is"), "retries": COUNT,
        "wait_s": Range(lo=0, lo_open=True),
    }

    def __init__(
        self,
        suite: str = "demo",
        env_kwargs: dict[str, Any] | None = None,
        episodes_per_task: int | None = None,
        tasks: list[str] | None = None,
        every_n_epochs: int | None = None,
        every_n_steps: int | None = None,
        num_workers: int = 2,
        video_episodes: int = 2,
        timeout_s: float = 600.0,
        python: str | None = None,
        suite_kwargs: dict[str, Any] | None = None,
        control: ControlConfig | None = None,
        noise_seed: int | None = 0,
        policy_url: str | None = None,
        policy_api_key: str | None = None,
        retries: int = 1,
        wait_s: float = 6 * 3600.0,
    ) -> None:
        check_settings("RolloutEvaluation", RolloutEvaluation, locals())
        self.suite, self.env_kwargs = suite, dict(env_kwargs or {})
        self.episodes_per_task, self.tasks = episodes_per_task, tasks
        self.every_n_epochs, self.every_n_steps = every_n_epochs, every_n_steps
        self.num_workers, self.video_episodes, self.timeout_s = num_workers, video_episodes, timeout_s
        self.python, self.suite_kwargs = python, dict(suite_kwargs or {})
        if retries < 0:
            raise ValueError(f"RolloutEvaluation.retries must be >= 0, got {retries}")
        self.control, self.noise_seed, self.retries = control or ControlConfig(), noise_seed, retries
        if policy_url is not None and not policy_url.startswith(("ws://", "wss://")):
            raise ValueError(f"RolloutEvaluation.policy_url={policy_url!r} must start with ws:// or wss://")
        self.policy_url, self.policy_api_key = policy_url, policy_api_key
        if wait_s <= 0:
            raise ValueError(f"RolloutEvaluation.wait_s must be > 0, got {wait_s}")
        self.wait_s, self._group = wait_s, None
        self.last_summary: EvalSummary | None = None
        self._last_step = -1

    # -- cadence -----------------------------------------------------------------------------------------
    def on_train_batch_end(self, trainer: L.Trainer, pl_module: L.LightningModule, *args: Any) -> None:
        if self.every_n_steps and trainer.global_step > 0 and trainer.global_step % self.every_n_steps == 0:
            self._evaluate_once_per_step(trainer, pl_module)

    def on_train_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if self.every_n_epochs and (trainer.current_epoch + 1) % self.every_n_epochs == 0:
            self._evaluate_once_per_step(trainer, pl_module)

    def _evaluate_once_per_step(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if trainer.global_step != self._last_step:  # both cadences may fire at one step
            self._last_step = trainer.global_step
            self.evaluate(trainer, pl_module)

    def on_validation_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if not trainer.sanity_checking and trainer.state.fn == TrainerFn.VALIDATING:
            self.evaluate(trainer, pl_module)

    def on_test_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self.evaluate(trainer, pl_module)

    # -- the evaluation ------------------------------------------------------------------------------------
    def output_dir(self, trainer: L.Trainer) -> Path:
        return Path(trainer.log_dir or trainer.default_root_dir) / "rollouts" / str(trainer.global_step)

    def evaluate(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        """Runs each rank's share of the rollouts, gathers them on rank 0, which writes and logs them.  A rerun at
        the same global step (with as many ranks) resumes from (or reuses) that step's results."""
        out_dir = self.output_dir(trainer)  # every rank: the log dir is broadcast from rank 0
        episodes = list_episodes(self.suite, self.tasks, self.episodes_per_task, **self.suite_kwargs)
        world, rank = trainer.world_size, trainer.global_rank
        started = time.monotonic()
        if world == 1:
            summary = self._run(trainer, pl_module, episodes, out_dir / "episodes.jsonl", self.video_episodes)
        else:
            share = shard_episodes(episodes, rank, world)
            first = rank * len(episodes) // world  # the share's position in the list: videos of the list's first
            videos = min(max(self.video_episodes - first, 0), len(share))
            with cpu_share(trainer.local_rank, trainer.num_devices):
                part = self._run(trainer, pl_module, share, out_dir / f"rank{rank}-of-{world}" / "episodes.jsonl",
                                 videos)
            summary = self._gather(part, out_dir / "episodes.jsonl", rank, started)
        self.last_summary = summary
        if trainer.is_global_zero:
            self._write_results(trainer, out_dir, summary)
            shifted = {tag: torch.tensor(value) for tag, value in shift_scalars(summary.records).items()}
            for tag, value in {**success_metrics(summary), **shifted}.items():
                pl_module.log(tag, value, rank_zero_only=True)  # step/epoch level chosen by the calling hook
            self._log_videos(trainer, summary)
        trainer.strategy.barrier("rollout_evaluation")  # every rank is past the gather: rank 0's writing only

    def _gather(self, part: EvalSummary, out_jsonl: Path, rank: int, started: float) -> EvalSummary:
        """Every rank's records on rank 0 (in its own gloo group, waiting up to ``wait_s``), written there to
        ``out_jsonl`` in episode id order; other ranks keep their own part.  ``started``: the evaluation's start
        (``time.monotonic``), so that the seconds include the wait for the slowest rank."""
        import torch.distributed as dist

        if self._group is None:  # made once, by every rank at the same hook
            self._group = dist.new_group(backend="gloo", timeout=timedelta(seconds=self.wait_s))
        parts: list[list[dict[str, Any]] | None] = [None] * dist.get_world_size(self._group)
        dist.all_gather_object(parts, part.records, group=self._group)
        if rank != 0:
            return part
        records = [dict(r) for r in latest_records(r for records in parts for r in records)]
        write_text_atomic(out_jsonl, "".join(json.dumps(r, sort_keys=True) + "\n" for r in records))
        return EvalSummary(summarize(records), records, time.monotonic() - started, out_jsonl, part.videos)

    def _run(self, trainer: L.Trainer, pl_module: L.LightningModule, episodes: Sequence[EpisodeSpec],
             out_jsonl: Path, video_episodes: int) -> EvalSummary:
        manifest = getattr(getattr(trainer, "datamodule", None), "manifest", None)
        was_training = pl_module.training
        pl_module.eval()
        served = None
        if self.policy_url is not None:
            from vjepa_wam.serve.client import RemotePolicy

            served = RemotePolicy(self.policy_url, self.policy_api_key, self.noise_seed)
        try:
            with torch.no_grad():
                return run_evaluation(
                    self.suite,
                    self.env_kwargs,
                    episodes,
                    served or pl_module.rollout_policy(noise_seed=self.noise_seed),
                    num_workers=self.num_workers,
                    out_jsonl=out_jsonl,
                    timeout_s=self.timeout_s,
                    python=self.python,
                    video_episodes=video_episodes,
                    retries=self.retries,
                    train_frames=train_frame_sizes(manifest) if manifest else None,
                    control=self.control,
                )
        finally:
            pl_module.train(was_training)
            if served is not None:
                served.close()

    def _write_results(self, trainer: L.Trainer, out_dir: Path, summary: EvalSummary) -> None:
        results = {
            "suite": self.suite,
            "global_step": trainer.global_step,
            "epoch": trainer.current_epoch,
            "ranks": trainer.world_size,
            "seconds": summary.seconds,
            "success_rate": summary.success_rate,
            "lost": summary.lost,
            "control": self.control.to_dict(),
            "tables": summary.tables,
        }
        if shift := shift_tables(summary.records):
            results["shift"] = shift
        write_text_atomic(out_dir / "results.json", json.dumps(results, indent=2, sort_keys=True) + "\n")

    def _log_videos(self, trainer: L.Trainer, summary: EvalSummary) -> None:
        for logger in trainer.loggers:
            writer = getattr(logger, "experiment", None)
            if not hasattr(writer, "_get_file_writer"):
                continue  # not a TensorBoard SummaryWriter
            for episode_id, frames in summary.videos.items():
                writer._get_file_writer().add_summary(
                    gif_summary(_tag(f"rollout/video/{episode_id}"), frames), trainer.global_step
                )
            writer.flush()


@contextmanager
def cpu_share(local_rank: int, local_ranks: int) -> Iterator[None]:
    """Runs the block (and the simulator workers it starts, which inherit it) on this rank's contiguous share of
    the CPUs, when the process may use every CPU of the node (ranks that the launcher pinned keep their CPUs)."""
    cpus = sorted(os.sched_getaffinity(0))
    if local_ranks <= 1 or len(cpus) != os.cpu_count() or len(cpus) < local_ranks:
        yield
        return
    per_rank = len(cpus) // local_ranks
    os.sched_setaffinity(0, cpus[local_rank * per_rank:(local_rank + 1) * per_rank])
    try:
        yield
    finally:
        os.sched_setaffinity(0, cpus)
