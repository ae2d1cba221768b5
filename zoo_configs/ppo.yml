# rl_zoo3 hyperparameters of plain (unconstrained) PPO on the SafetyBullet tasks, from pixels: the run whose
# Cost Regret normalises the others' (paper, section 5).
#   python -m sb3_latent_barrier.zoo train --algo ppo --env SafetyBullet/PointGoal1-v0
# Sources: "paper" = Zhan et al. 2024, section 5; "Safety Gym" = the PPO of Ray et al. 2019
# (safety-starter-agents, after Spinning Up); "SB3" = Stable-Baselines3's CnnPolicy.
# The settings of ppo_lagrangian.yml without the cost terms. n_timesteps counts agent steps, i.e. steps of the
# ActionRepeat-wrapped env.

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
  batch_size: 250
  n_epochs: 10                          # SB3 PPO default
  learning_rate: !!float 3e-4           # Safety Gym: pi_lr 3e-4
  gamma: 0.99                           # Safety Gym
  gae_lambda: 0.97                      # Safety Gym: lam
  clip_range: 0.2                       # Safety Gym: clip_ratio
  target_kl: 0.01                       # Safety Gym: target_kl
  ent_coef: 0.0                         # Safety Gym: ent_reg 0
  vf_coef: 0.5                          # SB3 PPO default
  max_grad_norm: 0.5                    # SB3 PPO default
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
