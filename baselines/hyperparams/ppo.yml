# Centralized PPO (baselines/vec_ppo.py --view centralized): one actor-critic on the team's
# observation (every agent's, concatenated), acting for every agent. rl-zoo3 convention as in
# ippo.yml; batch_size counts formation-samples (n_envs x n_steps per rollout).
formation_env/Tetrahedron-v1: &scratch
  policy: MlpPolicy
  n_envs: 64
  n_timesteps: !!float 3e6
  n_steps: 128
  batch_size: 1024
  n_epochs: 5
  learning_rate: lin_3e-4
  gamma: 0.99
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.0
  vf_coef: 0.5
  max_grad_norm: 0.5
  policy_kwargs: "dict(net_arch=[256, 256], log_std_init=-1.0)"

formation_env/DigitalTetrahedron-v1: &v1_digitaltetrahedron
  <<: *scratch

# v2 ids (each task's own RK4 substeps, docs/accuracy.md): the hyperparameters found on v1,
# unchanged
formation_env/Tetrahedron-v2:
  <<: *scratch
formation_env/DigitalTetrahedron-v2:
  <<: *v1_digitaltetrahedron
