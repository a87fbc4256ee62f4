"""Gymnasium environments of pilco-agent, installed as ``pilco_agent.envs``."""
