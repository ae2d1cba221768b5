# rl_zoo3 hyperparameters of LatentBarrierAgent (Zhan et al., L4DC 2024) on the SafetyBullet tasks.
#   python -m sb3_latent_barrier.zoo train --algo latent_barrier --env SafetyBullet/PointGoal1-v0
# Sources: "paper" = the paper (section 5) and its code, as recorded in the design notes; "Dreamer" =
# Hafner et al. 2020; "PlaNet" = Hafner et al. 2019; "Safety Gym" = Ray et al. 2019.
# n_timesteps counts agent steps, i.e. steps of the ActionRepeat-wrapped env (2 simulator steps each).

pixel-task-defaults: &defaults
  n_timesteps: !!float 1e6              # paper: 1M steps per task (2M on DoggoGoal1)
  policy: 'CnnPolicy'
  env_kwargs:
    obs_type: 'pixels'                  # paper, LAMBDA, Safe-SLAC: egocentric RGB camera
    image_size: 64                      # paper, LAMBDA, Safe-SLAC: 64x64
  env_wrapper:
    - envs_bullet.wrappers.ActionRepeat:
        repeat: 2                       # paper's code, LAMBDA, Safe-SLAC: action repeat 2 (costs summed)
    - sb3_latent_barrier.resume.ResetStateRecorder  # a resumed run redraws the episode it would have started
  episode_length: 500                   # 1000 simulator steps / action repeat 2
  learning_rate: !!float 6e-4           # Dreamer world-model learning rate (paper's code: 1e-4, later 1e-5)
  actor_learning_rate: !!float 8e-5     # paper's code: actor + barrier
  critic_learning_rate: !!float 8e-5    # paper's code
  buffer_size: 1000000                  # Dreamer: 1e6 steps (the whole run)
  learning_starts: 4000                 # paper's code: 8 random seed episodes of 500 agent steps
  batch_size: 32                        # PlaNet / paper: 32 sequences
  sequence_length: 50                   # PlaNet / paper: chunks of 50
  imagination_horizon: 15               # Dreamer: 15
  train_freq: 100                       # Dreamer: 100 updates every 1000 simulator steps
  gradient_steps: 20                    #   = 20 updates every 100 agent steps at action repeat 2
  gamma: 0.99                           # paper's code
  gae_lambda: 0.95                      # paper's code: lambda-returns
  safety_mode: 'barrier'                # paper: the latent barrier-like function
  barrier_margin: 0.01                  # paper's code: eta
  barrier_alpha: 0.02                   # paper's code: alpha (decrease weight 100 x dt 0.02)
  barrier_coefs: [1.0, 1.0, 1.0]        # paper's code: barrier weight 1
  cost_limit: 25.0                      # Safety Gym (only the 'lagrangian' mode reads it)
  exploration_noise: 0.1                # paper's code
  free_nats: 3.0                        # PlaNet / Dreamer / paper's code
  cost_pos_weight: 50.0                 # BCE weight of unsafe steps (Safe-SLAC / LAMBDA / SafeDreamer: x10-x100)
  max_grad_norm: 100.0                  # paper's code
  precision: 'auto'                     # bf16 autocast where the hardware has fast bf16
  policy_kwargs: "dict(cnn_depth=32, deter_size=200, stoch_size=30, hidden_size=200)"  # paper's code / PlaNet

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
