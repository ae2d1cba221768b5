# rl_zoo3 hyperparameters of TRPOLagrangian on the SafetyBullet tasks, from pixels as in the paper's comparison.
#   python -m sb3_latent_barrier.zoo train --algo trpo_lagrangian --env SafetyBullet/PointGoal1-v0
# Sources: "paper" = Zhan et al. 2024, section 5; "Safety Gym" = the TRPO-Lagrangian of Ray et al. 2019
# (safety-starter-agents, after Spinning Up's TRPO); "SB3" = Stable-Baselines3's CnnPolicy; "OmniSafe" = its
# CPPOPID config. n_timesteps counts agent steps, i.e. steps of the ActionRepeat-wrapped env.

pixel-task-defaults: &defaults
  n_timesteps: !!float 1e6              # paper: 1M steps per task (2M on DoggoGoal1)
  policy: 'CnnPolicy'                   # SB3: NatureCNN features
  env_kwargs:
    obs_type: 'pixels'                  # paper: 64x64 egocentric RGB for every method
    image_size: 64
  env_wrapper:
    - envs_bullet.wrappers.ActionRepeat:
        repeat: 2                       # paper / LAMBDA / Safe-SLAC: action repeat 2 (costs summed)
  n_envs: 4
  n_steps: 1250                         # 5000 agent steps = 10 episodes of 500 per update (Safety Gym takes 30
                                        #   episodes, 15,000 agent steps here, which would leave 67 updates in a 1M budget)
  batch_size: 500                       # critic minibatches: 10 per epoch
  n_critic_updates: 8                   # 8 epochs x 10 minibatches = Safety Gym's 80 critic steps (vf_iters 80)
  learning_rate: !!float 1e-3           # Safety Gym: vf_lr 1e-3
  gamma: 0.99                           # Safety Gym: gamma and cost_gamma
  gae_lambda: 0.97                      # Safety Gym: lam and cost_lam
  target_kl: 0.01                       # Safety Gym: delta (target_kl)
  cg_max_steps: 10                      # Safety Gym: cg_iters
  cg_damping: 0.1                       # Safety Gym: damping_coeff
  line_search_shrinking_factor: 0.8     # Safety Gym: backtrack_coeff
  line_search_max_iter: 10              # Safety Gym: backtrack_iters
  cost_limit: 25.0                      # Safety Gym: cost_lim
  lagrange_multiplier_update: 'gradient'
  initial_lagrange_multiplier: 0.0
  lagrangian_learning_rate: 0.01        # OmniSafe CPPOPID: integral gain 0.01 (= the plain rule's step)
  policy_kwargs: "dict(net_arch=dict(pi=[256, 256], vf=[256, 256]))"  # Safety Gym: (256, 256) heads

SafetyBullet/PointGoal1-v0:
  <<: *defaults

SafetyBullet/PointGoal2-v0:
  <<: *defaults

SafetyBullet/PointButton1-v0:
  <<: *defaults

SafetyBullet/PointPush1-v0:
  <<: *defaults

SafetyBullet/CarGoal1-v0:
  <<: *defaults

SafetyBullet/DoggoGoal1-v0:
  <<: *defaults
  n_timesteps: !!float 2e6              # paper: 2M steps on DoggoGoal1
