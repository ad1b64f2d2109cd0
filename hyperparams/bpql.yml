# BPQL (Kim et al., NeurIPS 2023) for rl-zoo3: python -m rl_zoo3.train --algo bpql --env HalfCheetah-Delay32-v5 --conf-file hyperparams/bpql.yml
# The critic learns on the observed state, the actor on the flattened augmented state; no belief needed.
# rl-zoo3 hands BPQL a VecEnv, so the delayed env is built flat (env_kwargs flatten: true).
# Same SAC settings as hyperparams/dfbt_sac.yml.

pendulum: &pendulum
  n_timesteps: !!float 2e4
  policy: MlpPolicy
  learning_rate: !!float 1e-3

mujoco: &mujoco
  n_timesteps: !!float 1e6
  policy: MlpPolicy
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
