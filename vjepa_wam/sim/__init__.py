"""Simulation rollout evaluation (LIBERO, LIBERO-Plus, RoboCasa-GR1, the demo task): no torch, no Lightning.

Importing this package imports no simulator: adapters are registered by ``"module:Class"`` and built lazily
(in worker subprocesses).  Entry points: :func:`list_episodes`, :func:`run_evaluation`, :func:`merge_results`.
"""

from vjepa_wam.policy.request import PolicyRequest
from vjepa_wam.sim.base import (
    EnvSpec,
    EpisodeOutcome,
    EpisodeSpec,
    Observation,
    Policy,
    SimEnv,
    available_envs,
    list_episodes,
    make_env,
    register_env,
    run_episode,
)
from vjepa_wam.sim.evaluate import EvalSummary, run_evaluation, shard_episodes
from vjepa_wam.sim.results import merge_results, summarize

__all__ = [
    "EnvSpec", "EpisodeOutcome", "EpisodeSpec", "EvalSummary", "Observation", "Policy", "PolicyRequest", "SimEnv",
    "available_envs", "list_episodes", "make_env", "merge_results", "register_env", "run_episode", "run_evaluation",
    "shard_episodes", "summarize",
]
