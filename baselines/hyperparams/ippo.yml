# Decentralized PPO (baselines/vec_ppo.py --view grouped): one actor-critic per agent kind,
# each agent on its own observation. rl-zoo3 convention: one entry per Gymnasium id, rl-zoo3's
# key names (n_envs, n_timesteps, n_steps, batch_size, n_epochs, policy_kwargs, ...); flags
# given to the trainer override them. batch_size counts agent-samples (a rollout holds
# n_envs x n_steps x agents-of-the-kind of them). How these were found: hyperparams/README.md.
formation_env/Tetrahedron-v1: &scratch
  policy: MlpPolicy
  n_envs: 64
  n_timesteps: !!float 4e6
  n_steps: 128
  n_epochs: 5
  learning_rate: lin_3e-4
  gamma: 0.99
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.0
  vf_coef: 0.5
  max_grad_norm: 0.5
  policy_kwargs: "dict(net_arch=[128, 128], log_std_init=-1.0)"

formation_env/DigitalTetrahedron-v1: &v1_digitaltetrahedron
  <<: *scratch

# Residual PPO on the adaptive controller (zero-initialised mean: the untrained policy is its
# base). residual_scale = u_max: the residual can override the base entirely, which a failing
# base (reference_input=measured) needs; the small initial std keeps a working base working.
formation_env/TetrahedronResidual-v1: &residual
  <<: *scratch
  n_timesteps: !!float 2e6
  warmup_updates: 5
  policy_kwargs: "dict(net_arch=[128, 128], log_std_init=-3.0)"
  env_kwargs:
    residual_scale: 100.0

formation_env/DigitalTetrahedronResidual-v1: &v1_digitaltetrahedronresidual
  <<: *residual

# v2 ids (each task's own RK4 substeps, docs/accuracy.md): the hyperparameters found on v1,
# unchanged
formation_env/Tetrahedron-v2:
  <<: *scratch
formation_env/DigitalTetrahedron-v2:
  <<: *v1_digitaltetrahedron
formation_env/TetrahedronResidual-v2:
  <<: *residual
formation_env/DigitalTetrahedronResidual-v2:
  <<: *v1_digitaltetrahedronresidual

# v3 residual ids: residual PPO on the sampled-data PID base (the agents' information). The base
# already forms on every seed, so the residual starts small (std e^-3 of residual_scale = 10 N)
# and the critic learns alone for the first 5 updates.
formation_env/TetrahedronResidual-v3: &residual_pid
  <<: *scratch
  n_timesteps: !!float 1e6
  warmup_updates: 5
  policy_kwargs: "dict(net_arch=[128, 128], log_std_init=-3.0)"
formation_env/DigitalTetrahedronResidual-v3:
  <<: *residual_pid
