"""The comparison harness: PILCO and stable-baselines3 agents on the same seeded evaluation
episodes, the same metrics, parallel runs (joblib or Dask), resumable JSON-lines results, and
the thesis' assessment (:mod:`pilco_agent.harness.reproduce`).

See ``docs/harness.md`` for the walk-through and the SB3 hyper-parameters.
"""
from pilco_agent.harness.agents import (
                                        AGENT_KINDS,
                                        PILCO_KINDS,
                                        SB3_HYPERPARAMS,
                                        SB3_KINDS,
                                        AngleFeatureObservation,
                                        RawObservationInfo,
                                        agent_kinds,
                                        build_agent,
                                        load_agent,
                                        make_env,
)
from pilco_agent.harness.evaluation import evaluate_agent
from pilco_agent.harness.experiment import (
                                        AgentSpec,
                                        Experiment,
                                        ResultStore,
                                        drop_cut_tail,
                                        read_records,
                                        run_experiment,
                                        run_task,
                                        strip_timing,
)
from pilco_agent.harness.metrics import (
                                        aggregate,
                                        episode_metrics,
                                        evaluation_summary,
                                        interaction_ratio,
                                        learning_curve,
                                        run_summary,
)

__all__ = [
    "AGENT_KINDS", "PILCO_KINDS", "SB3_HYPERPARAMS", "SB3_KINDS", "AgentSpec",
    "AngleFeatureObservation", "Experiment", "RawObservationInfo", "ResultStore", "aggregate",
    "agent_kinds", "build_agent", "drop_cut_tail",
    "episode_metrics", "evaluate_agent", "evaluation_summary", "interaction_ratio",
    "learning_curve", "load_agent", "make_env", "read_records", "run_experiment",
    "run_summary", "run_task",
    "strip_timing",
]
