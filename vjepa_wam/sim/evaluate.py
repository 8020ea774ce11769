"""Rollout evaluation: episodes over worker subprocesses, one batched policy call per round, JSONL results.

``run_evaluation`` keeps the policy in this (the trainer's) process.  Every round it waits for each busy
worker to ask for an action chunk (or to finish), up to ``batch_window_s`` after the first message so a
worker that is building its simulator does not stall the others, then calls ``policy.act`` once on all
pending requests.  Each finished episode is appended to the JSONL at once (fsynced, ``vjepa_wam.sim.results``); a
rerun skips the ids already there, so an interrupted evaluation resumes.

An episode lost to the simulator rather than decided by the policy (its worker crashed, did not answer within
``timeout_s``, or could not build the simulator) is an infrastructure failure: the worker is restarted and the
episode run again, up to ``retries`` more times (default once).  One lost on every attempt is recorded with
``lost: true``; ``success_rate`` counts policy outcomes only and every table says how many episodes were
``lost``; a rerun (resume) runs lost episodes again instead of counting them.  Exceptions inside the episode
loop (a malformed action chunk, the simulator raising on an action) stay policy failures.

``shard_episodes`` splits an episode list deterministically (``--shard i/n``, e.g. a SLURM array) and
``merge_results`` turns any set of JSONL files into the same tables as one unsharded run.

CLI::

    python -m vjepa_wam.sim.evaluate run --suite libero_spatial --policy my.module:factory \
        --policy-kwargs '{"ckpt": "last.ckpt"}' --num-workers 4 --out results/libero_spatial.jsonl
    python -m vjepa_wam.sim.evaluate run --suite demo --policy ws://127.0.0.1:8000 --out results/remote.jsonl
    python -m vjepa_wam.sim.evaluate run --suite demo --policy ... --control '{"mode": "rtc", "delay_steps": 4}' ...
    python -m vjepa_wam.sim.evaluate merge results/shard-*.jsonl --out results/tables.json
"""

from __future__ import annotations

import argparse
import importlib
import json
import re
import selectors
import sys
import time
import warnings
from collections import defaultdict, deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vjepa_wam.control.config import ControlConfig
from vjepa_wam.core.io import write_text_atomic, write_video
from vjepa_wam.policy.request import PolicyRequest, WireKeys
from vjepa_wam.sim.base import EnvSpec, EpisodeSpec, Policy, env_entry, list_episodes
from vjepa_wam.sim.results import append_result, is_lost, latest_records, merge_results, read_results, summarize
from vjepa_wam.sim.worker import WorkerDied, WorkerProcess, query_env_spec

VIDEO_FPS = 10
ControlOf = Callable[[EpisodeSpec], ControlConfig]  # per-episode execution modes (one evaluation, many settings)


# -- sharding --------------------------------------------------------------------------------------------
def parse_shard(text: str) -> tuple[int, int]:
    """``"i/n"`` -> (i, n) with 0 <= i < n."""
    match = re.fullmatch(r"\s*(\d+)\s*/\s*(\d+)\s*", text)
    if not match or not 0 <= int(match.group(1)) < int(match.group(2)):
        raise ValueError(f"shard {text!r} must look like 'i/n' with 0 <= i < n")
    return int(match.group(1)), int(match.group(2))


def shard_episodes(episodes: Sequence[EpisodeSpec], index: int, count: int) -> list[EpisodeSpec]:
    """The ``index``-th of ``count`` contiguous, balanced blocks (contiguous keeps one task per worker)."""
    if not 0 <= index < count:
        raise ValueError(f"shard index {index} must be in [0, {count})")
    n = len(episodes)
    return list(episodes[index * n // count:(index + 1) * n // count])


# -- the evaluation loop ----------------------------------------------------------------------------------
@dataclass
class EvalSummary:
    """Result of :func:`run_evaluation`.

    Args:
        tables: :func:`summarize` over the requested episodes (resumed ones included).
        records: one JSONL record per requested episode.
        seconds: wall time of this call.
        out_jsonl: the results file.
        videos: episode id -> (T, H, W, 3) uint8 frames of the recorded episodes run by this call.
    """

    tables: dict[str, Any]
    records: list[dict[str, Any]]
    seconds: float
    out_jsonl: Path
    videos: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def success_rate(self) -> float:
        """Successes over policy outcomes (lost episodes are not failures)."""
        return float(self.tables["pooled"]["success_rate"])

    @property
    def lost(self) -> int:
        """Episodes the simulator lost on every attempt (crash, timeout, no simulator)."""
        return int(self.tables["pooled"]["lost"])


@dataclass
class _Slot:
    worker: WorkerProcess
    episode: EpisodeSpec | None = None
    started: float = 0.0
    sent_at: float = 0.0
    deadline: float = 0.0
    env_key: str = ""
    fresh: bool = False  # no request of the current attempt at its episode yet


def _env_key(episode: EpisodeSpec) -> str:
    return json.dumps(episode.env_kwargs, sort_keys=True, default=str)


def _pick(queue: deque[EpisodeSpec], env_key: str) -> EpisodeSpec:
    """The next queued episode that reuses the worker's simulator, else the head of the queue."""
    for index, episode in enumerate(queue):
        if _env_key(episode) == env_key:
            del queue[index]
            return episode
    return queue.popleft()


def episode_record(episode: EpisodeSpec, success: bool, steps: int, seconds: float, reason: str,
                   instruction: str = "", infra_failures: Sequence[str] = (), lost: bool = False,
                   jerk: float | None = None) -> dict[str, Any]:
    """The results JSONL's record of one episode (``vjepa_wam.sim.results.RESULT_KEYS``)."""
    return {"episode_id": episode.episode_id, "suite": episode.suite, "task": episode.task,
            "category": episode.category, "seed": episode.seed, "init_state": episode.init_state,
            "instruction": instruction, "success": bool(success), "steps": int(steps), "seconds": round(seconds, 3),
            "failure_reason": "" if success else reason, "lost": lost, "infra_failures": list(infra_failures),
            "jerk": jerk}


def _gather(slots: list[_Slot], batch_window_s: float) -> list[tuple[_Slot, dict[str, Any] | None, str]]:
    """One message (or a failure reason) from every busy slot, or from those that answered within the window."""
    waiting = {id(s): s for s in slots if s.episode is not None}
    events: list[tuple[_Slot, dict[str, Any] | None, str]] = []
    first_at: float | None = None
    with selectors.DefaultSelector() as selector:
        for slot in waiting.values():
            selector.register(slot.worker.fileno(), selectors.EVENT_READ, slot)
        while waiting:
            now = time.monotonic()
            for slot in [s for s in waiting.values() if now >= s.deadline]:
                events.append((slot, None, f"timeout: no reply within {slot.deadline - slot.sent_at:.0f}s"))
                selector.unregister(slot.worker.fileno())
                del waiting[id(slot)]
            if not waiting or (first_at is not None and now - first_at >= batch_window_s):
                break
            limit = min(s.deadline for s in waiting.values()) - now
            if first_at is not None:
                limit = min(limit, first_at + batch_window_s - now)
            for key, _ in selector.select(timeout=max(limit, 0.0)):
                slot = key.data
                try:
                    message = slot.worker.poll_message()
                except WorkerDied as err:
                    events.append((slot, None, f"worker crashed: {err}"))
                else:
                    if message is None:
                        continue  # a partial message; wait for the rest
                    events.append((slot, message, ""))
                first_at = time.monotonic() if first_at is None else first_at
                selector.unregister(slot.worker.fileno())
                del waiting[id(slot)]
    return events


class _Evaluation:
    """State of one :func:`run_evaluation` call (kept small so each step is a short method)."""

    def __init__(self, target: str, env_kwargs: Mapping[str, Any], out: Path, timeout_s: float,
                 video_ids: set[str], video_dir: Path, queue: deque[EpisodeSpec], retries: int = 1,
                 train_frames: Mapping[str, Sequence[int]] | None = None,
                 control: ControlConfig | ControlOf | None = None) -> None:
        self.target, self.env_kwargs, self.out, self.timeout_s = target, dict(env_kwargs), out, timeout_s
        self.control = control or ControlConfig()
        self.video_ids, self.video_dir, self.queue, self.retries = video_ids, video_dir, queue, retries
        self.train_frames = dict(train_frames) if train_frames else None  # checked at the first request
        self.videos: dict[str, np.ndarray] = {}
        self.infra_failures: dict[str, list[str]] = defaultdict(list)  # episode id -> reasons of its lost attempts

    def begin(self, slot: _Slot, episode: EpisodeSpec) -> None:
        slot.episode, slot.started = episode, time.monotonic()
        slot.deadline, slot.env_key = slot.started + self.timeout_s, _env_key(episode)
        slot.fresh = True
        if not slot.worker.alive:
            slot.worker.start()  # first episode, or a replacement after a crash or timeout
        self.send(slot, {"cmd": "episode", "target": self.target, "env_kwargs": self.env_kwargs,
                         "episode": episode.to_dict(), "record_video": episode.episode_id in self.video_ids,
                         "video_fps": VIDEO_FPS, "control": self.control_of(episode).to_dict()})

    def control_of(self, episode: EpisodeSpec) -> ControlConfig:
        return self.control if isinstance(self.control, ControlConfig) else self.control(episode)

    def send(self, slot: _Slot, message: Mapping[str, Any]) -> None:
        try:
            slot.worker.send(message)
            slot.sent_at = time.monotonic()
            slot.deadline = slot.sent_at + self.timeout_s
        except WorkerDied as err:
            self.fail(slot, f"worker crashed: {err}")

    def fail(self, slot: _Slot, reason: str) -> None:
        """The worker crashed or hung: restart it (lazily) and retry the episode or record it lost."""
        slot.worker.kill()
        self.lose(slot, reason)

    def lose(self, slot: _Slot, reason: str) -> None:
        """An infrastructure failure of the slot's episode: run it again first, up to ``retries`` more times."""
        assert slot.episode is not None
        slot.env_key = ""
        failures = self.infra_failures[slot.episode.episode_id]
        failures.append(reason)
        if len(failures) <= self.retries:
            self.queue.appendleft(slot.episode)
            slot.episode = None
        else:
            self.finish(slot, success=False, steps=0, reason=reason, lost=True)

    def finish(self, slot: _Slot, success: bool, steps: int, reason: str, instruction: str = "",
               lost: bool = False, jerk: float | None = None) -> None:
        assert slot.episode is not None
        failures = self.infra_failures.pop(slot.episode.episode_id, [])
        append_result(self.out, episode_record(slot.episode, success, steps, time.monotonic() - slot.started,
                                               reason, instruction, failures, lost, jerk))
        slot.episode = None

    def handle(self, slot: _Slot, message: dict[str, Any], requests: list[tuple[_Slot, PolicyRequest]]) -> None:
        assert slot.episode is not None
        kind = message.get("type")
        if kind == "request":
            request = PolicyRequest.from_dict(message["request"], WireKeys(message["views"]))
            if self.train_frames is not None:
                check_render_size(request.frames, self.train_frames)
                self.train_frames = None
            requests.append((slot, request.replace(episode_id=slot.episode.episode_id, first=slot.fresh)))
            slot.fresh = False
        elif kind == "result":
            if message.get("video") is not None:
                self.save_video(slot.episode.episode_id, message["video"])
            self.finish(slot, message["success"], message["steps"], message["reason"], message["instruction"],
                        jerk=message.get("jerk"))
        elif kind == "error":
            slot.env_key = ""
            error = message["error"].strip().splitlines()[-1][-300:]
            if message.get("stage") == "env":  # the simulator could not be built: no policy outcome
                self.lose(slot, "simulator not built: " + error)
            else:
                self.finish(slot, False, 0, "episode error: " + error)
        else:
            self.fail(slot, f"worker sent unknown message type {kind!r}")

    def run(self, slots: list[_Slot], policy: Policy, batch_window_s: float) -> None:
        """Rounds until every episode is recorded: assign idle workers, gather, one batched policy call."""
        queue = self.queue
        while queue or any(s.episode is not None for s in slots):
            for slot in slots:
                if slot.episode is None and queue:
                    self.begin(slot, _pick(queue, slot.env_key))
            requests: list[tuple[_Slot, PolicyRequest]] = []
            for slot, message, failure in _gather(slots, batch_window_s):
                if message is None:
                    self.fail(slot, failure)
                else:
                    self.handle(slot, message, requests)
            if requests:
                chunks = policy.act([r for _, r in requests])
                if len(chunks) != len(requests):
                    raise ValueError(f"policy.act returned {len(chunks)} chunks for {len(requests)} requests")
                for (slot, _), chunk in zip(requests, chunks):
                    self.send(slot, {"cmd": "actions", "actions": np.asarray(chunk, dtype=np.float64)})

    def save_video(self, episode_id: str, frames_THWC: np.ndarray) -> None:
        self.videos[episode_id] = frames_THWC
        name = re.sub(r"[^A-Za-z0-9_.-]+", "_", episode_id) + ".mp4"
        write_rollout_video(self.video_dir / name, frames_THWC, VIDEO_FPS)


def check_render_size(frames: Mapping[str, np.ndarray], train_frames: Mapping[str, Sequence[int]]) -> None:
    """Warns when a view's rollout frames (2, H, W, 3) are of another size than the training data's (H, W)."""
    differ = [f"{view} renders {f.shape[1]}x{f.shape[2]} px, the training data holds "
              f"{train_frames[view][0]}x{train_frames[view][1]} px"
              for view, f in frames.items()
              if view in train_frames and tuple(f.shape[1:3]) != tuple(train_frames[view])]
    if differ:
        warnings.warn(
            f"rollout frames are not the training data's size ({'; '.join(differ)}): the encoder resizes both to "
            "its input size, but the policy sees other detail than it was trained on. Render at the data's size "
            "(env_kwargs image_size) or train on data of the render size (docs/integrity.md \"The paper's LIBERO "
            "set\")",
            stacklevel=2,
        )


def train_frame_sizes(manifest: Mapping[str, Any]) -> dict[str, tuple[int, int]]:
    """view -> (H, W) of the frames of an episode manifest (``vjepa-wam-prep``'s ``manifest.json``)."""
    return {view: (int(spec["shape"][1]), int(spec["shape"][2])) for view, spec in manifest["keys"]["frames"].items()}


def env_spec(env_name: str, env_kwargs: Mapping[str, Any] | None, log_path: Path, episode: EpisodeSpec | None = None,
             python: str | None = None, timeout_s: float = 600.0) -> EnvSpec:
    """The :class:`EnvSpec` of a suite's simulator with ``env_kwargs`` (and ``episode``'s own), asked of a worker
    subprocess: the simulator may need its own interpreter and is never imported here."""
    kwargs = {**(env_kwargs or {}), **(episode.env_kwargs if episode else {})}
    fields = query_env_spec(env_entry(env_name).target, kwargs, python, log_path, timeout_s)
    return EnvSpec(**{k: tuple(v) if isinstance(v, list) else v for k, v in fields.items()})


def write_rollout_video(path: Path, frames_THWC: np.ndarray, fps: int) -> None:
    """H.264 MP4 (yuv420p) of an episode's uint8 RGB frames; odd sizes are padded to even."""
    frames_THWC = np.pad(frames_THWC, ((0, 0), (0, frames_THWC.shape[1] % 2), (0, frames_THWC.shape[2] % 2), (0, 0)))
    path.parent.mkdir(parents=True, exist_ok=True)
    write_video(path, frames_THWC, fps)


def run_evaluation(
    env_name: str,
    env_kwargs: Mapping[str, Any] | None,
    episodes: Sequence[EpisodeSpec],
    policy: Policy,
    num_workers: int = 1,
    out_jsonl: str | Path = "rollouts/episodes.jsonl",
    timeout_s: float = 600.0,
    python: str | None = None,
    video_episodes: int = 0,
    batch_window_s: float = 1.0,
    retries: int = 1,
    train_frames: Mapping[str, Sequence[int]] | None = None,
    control: ControlConfig | ControlOf | None = None,
) -> EvalSummary:
    """Evaluates ``policy`` on ``episodes`` of suite ``env_name`` with ``num_workers`` simulator processes.

    Args:
        env_name: registered suite (or ``module:Class``) whose adapter the workers build.
        env_kwargs: constructor arguments shared by all episodes (each episode adds its own).
        episodes: what to run; ids already in ``out_jsonl`` are skipped (resume).
        policy: answers batches of :class:`PolicyRequest` in this process.
        num_workers: simulator subprocesses.
        out_jsonl: per-episode results, appended; worker logs go to ``<dir>/workers/``, videos to ``<dir>/videos/``.
        timeout_s: longest a worker may take to answer one message (building the simulator included).
        python: interpreter for the workers (None: this one).
        video_episodes: record videos of the first this many requested episodes.
        batch_window_s: how long a round waits for slower workers once one has answered.
        retries: runs again of an episode lost to the simulator (worker crash, timeout, no simulator) before it is
            recorded as lost; episodes already recorded as lost in ``out_jsonl`` are run again too.
        train_frames: view -> (H, W) of the training data's frames (:func:`train_frame_sizes`); the first request's
            frames are compared with them, and a warning names every view rendered at another size.
        control: how the workers execute the chunks (``vjepa_wam.control.ControlConfig``, or a function of the
            episode giving one; None: ``sync``).
    """
    start = time.monotonic()
    ids = [e.episode_id for e in episodes]
    if len(set(ids)) != len(ids):
        raise ValueError("episode ids must be unique; duplicates: "
                         f"{sorted({i for i in ids if ids.count(i) > 1})[:5]}")
    out = Path(out_jsonl)
    out.parent.mkdir(parents=True, exist_ok=True)
    if retries < 0:
        raise ValueError(f"retries={retries}: expected >= 0 (runs again of an episode lost to the simulator)")
    done = {r["episode_id"] for r in latest_records(read_results(out)) if not is_lost(r)}  # lost ones: run again
    queue = deque(e for e in episodes if e.episode_id not in done)
    state = _Evaluation(env_entry(env_name).target, env_kwargs or {}, out, timeout_s,
                        {e.episode_id for e in episodes[:video_episodes]}, out.parent / "videos", queue, retries,
                        train_frames, control)
    slots = [_Slot(WorkerProcess(python, out.parent / "workers" / f"worker-{i}.log"))
             for i in range(max(1, min(num_workers, len(queue))))] if queue else []
    try:
        state.run(slots, policy, batch_window_s)
    finally:
        for slot in slots:
            slot.worker.close()
    wanted = set(ids)
    records = [r for r in latest_records(read_results(out)) if r["episode_id"] in wanted]
    return EvalSummary(summarize(records), [dict(r) for r in records], time.monotonic() - start, out, state.videos)


# -- CLI ----------------------------------------------------------------------------------------------------
def load_policy(spec: str, kwargs: Mapping[str, Any]) -> Policy:
    """``module:factory`` -> factory(**kwargs); ``ws://HOST:PORT`` -> a served policy (``RemotePolicy(url, **kwargs)``:
    ``api_key``, ``noise_seed``)."""
    if spec.startswith(("ws://", "wss://")):
        from vjepa_wam.serve.client import RemotePolicy

        return RemotePolicy(spec, **kwargs)
    module_name, _, attr = spec.partition(":")
    if not module_name or not attr:
        raise ValueError(f"--policy {spec!r} must look like 'package.module:factory' or 'ws://HOST:PORT'")
    factory = getattr(importlib.import_module(module_name), attr, None)
    if not callable(factory):
        raise TypeError(f"--policy {spec!r}: {attr!r} is not a callable in {module_name}")
    return factory(**kwargs)


def _json_arg(text: str) -> dict[str, Any]:
    value = json.loads(text)
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError(f"expected a JSON object, got {text!r}")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m vjepa_wam.sim.evaluate", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="evaluate a policy in simulation")
    run.add_argument("--suite", required=True, help="registered suite: libero, libero_spatial, ..., libero_plus, "
                                                    "robocasa_gr1, demo (or module:Class)")
    run.add_argument("--policy", required=True, help="module:factory returning a Policy, or ws://HOST:PORT (a server)")
    run.add_argument("--policy-kwargs", type=_json_arg, default={}, help="JSON object passed to the factory")
    run.add_argument("--control", type=_json_arg, default={},
                     help='chunk execution (vjepa_wam.control.ControlConfig), e.g. \'{"mode": "rtc", "latency_ms": '
                          '178}\': mode sync|sync_te|async|async_te|rtc, delay_steps, latency_ms, control_hz, '
                          'ensemble_decay, one_euro {min_cutoff, beta, d_cutoff}, max_guidance')
    run.add_argument("--env-kwargs", type=_json_arg, default={}, help="JSON object passed to the env constructor")
    run.add_argument("--suite-kwargs", type=_json_arg, default={}, help="JSON object of episode-listing options")
    run.add_argument("--tasks", nargs="*", default=None, help="task indices or names (default: all)")
    run.add_argument("--episodes-per-task", type=int, default=None, help="default: the suite's protocol")
    run.add_argument("--shard", default="0/1", help="run the i-th of n deterministic shards, 'i/n'")
    run.add_argument("--num-workers", type=int, default=1, help="simulator subprocesses")
    run.add_argument("--out", required=True, help="results JSONL (appended; rerun resumes)")
    run.add_argument("--timeout", type=float, default=600.0, help="seconds a worker may take per reply")
    run.add_argument("--data-root", default=None,
                     help="the training dataset root: its frame size is compared with the rollout renders")
    run.add_argument("--retries", type=int, default=1,
                     help="runs again of an episode lost to the simulator (crash, timeout) before it is recorded lost")
    run.add_argument("--python", default=None, help="interpreter for the workers (default: this one)")
    run.add_argument("--video-episodes", type=int, default=0, help="record videos of the first N episodes")
    merge = sub.add_parser("merge", help="merge result JSONL files (shards) into tables")
    merge.add_argument("files", nargs="+", help="results JSONL files")
    merge.add_argument("--out", default=None, help="write the tables JSON here (default: print)")
    return parser


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    args = build_parser().parse_args(argv)
    if args.command == "merge":
        tables = merge_results(args.files)
    else:
        index, count = parse_shard(args.shard)
        episodes = shard_episodes(list_episodes(args.suite, args.tasks, args.episodes_per_task, **args.suite_kwargs),
                                  index, count)
        control = ControlConfig.from_dict(args.control)
        policy = load_policy(args.policy, args.policy_kwargs)
        train_frames = None
        if args.data_root:
            from vjepa_wam.data.shards import load_manifest

            train_frames = train_frame_sizes(load_manifest(args.data_root))
        summary = run_evaluation(args.suite, args.env_kwargs, episodes, policy, args.num_workers, args.out,
                                 args.timeout, args.python, args.video_episodes, retries=args.retries,
                                 train_frames=train_frames, control=control)
        tables = summary.tables
        args.out = str(Path(args.out).with_suffix(".tables.json"))
    text = json.dumps(tables, indent=2, sort_keys=True)
    if args.out:
        write_text_atomic(args.out, text + "\n")
    print(text if args.command == "merge" and not args.out else json.dumps(tables["pooled"]))
    return tables


if __name__ == "__main__":
    main(sys.argv[1:])
