# ADRL / AD-SAC (Wu et al., ICML 2024) for rl-zoo3: python -m rl_zoo3.train --algo adrl --env HalfCheetah-Delay32-v5 --conf-file hyperparams/adrl.yml
# A delay-free auxiliary task (aux_delay 0, ADRL's default) with its own actor bootstraps the delayed agent's critic.
# rl-zoo3 hands ADRL a VecEnv, so the delayed env is built flat (env_kwargs flatten: true).
# Same SAC settings as hyperparams/bpql.yml, with ADRL's N = 3.

pendulum: &pendulum
  n_timesteps: !!float 2e4
  policy: MlpPolicy
  n_steps: 3
  learning_rate: !!float 1e-3

mujoco: &mujoco
  n_timesteps: !!float 1e6
  policy: MlpPolicy
  n_steps: 3
  learning_rate: !!float 3e-4
  buffer_size: 1000000
  batch_size: 256
  tau: 0.005
  gamma: 0.99
  learning_starts: 5000
  policy_kwargs: "dict(net_arch=[256, 256])"

Pendulum-Delay8-v1:
  <<: *pendulum
  env_kwargs:
    flatten: true

Pendulum-Delay32-v1:
  <<: *pendulum
  env_kwargs:
    flatten: true

Pendulum-Delay128-v1:
  <<: *pendulum
  env_kwargs:
    flatten: true

Pendulum-DelayU1to8-v1:
  <<: *pendulum
  env_kwargs:
    flatten: true

Pendulum-DelayU1to32-v1:
  <<: *pendulum
  env_kwargs:
    flatten: true

Pendulum-DelayU1to128-v1:
  <<: *pendulum
  env_kwargs:
    flatten: true

Pendulum-Delay16-v1:
  <<: *pendulum
  env_kwargs:
    flatten: true

HalfCheetah-Delay8-v5:
  <<: *mujoco
  env_kwargs:
    flatten: true

HalfCheetah-Delay32-v5:
  <<: *mujoco
  env_kwargs:
    flatten: true

HalfCheetah-Delay128-v5:
  <<: *mujoco
  env_kwargs:
    flatten: true

HalfCheetah-DelayU1to8-v5:
  <<: *mujoco
  env_kwargs:
    flatten: true

HalfCheetah-DelayU1to32-v5:
  <<: *mujoco
  env_kwargs:
    flatten: true

HalfCheetah-DelayU1to128-v5:
  <<: *mujoco
  env_kwargs:
    flatten: true

Hopper-Delay8-v5:
  <<: *mujoco
  env_kwargs:
    flatten: true

Hopper-Delay32-v5:
  <<: *mujoco
  env_kwargs:
    flatten: true

Hopper-Delay128-v5:
  <<: *mujoco
  env_kwargs:
    flatten: true

Hopper-DelayU1to8-v5:
  <<: *mujoco
  env_kwargs:
    flatten: true

Hopper-DelayU1to32-v5:
  <<: *mujoco
  env_kwargs:
    flatten: true

Hopper-DelayU1to128-v5:
  <<: *mujoco
  env_kwargs:
    flatten: true

Walker2d-Delay8-v5:
  <<: *mujoco
  env_kwargs:
    flatten: true

Walker2d-Delay32-v5:
  <<: *mujoco
  env_kwargs:
    flatten: true

Walker2d-Delay128-v5:
  <<: *mujoco
  env_kwargs:
    flatten: true

Walker2d-DelayU1to8-v5:
  <<: *mujoco
  env_kwargs:
    flatten: true

Walker2d-DelayU1to32-v5:
  <<: *mujoco
  env_kwargs:
    flatten: true

Walker2d-DelayU1to128-v5:
  <<: *mujoco
  env_kwargs:
    flatten: true
