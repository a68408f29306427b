"""Training scripts (SB3) and the evaluation entry point; see baselines/README or each script's docstring.

``sac.py`` (SAC/TD3, residual SAC), ``ppo.py`` (PPO, residual PPO, parameter sharing),
``evaluate.py`` (= ``formation-env evaluate``), ``common.py`` (shared pieces).
"""
