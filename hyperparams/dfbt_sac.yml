# DFBT-SAC for rl-zoo3: python -m rl_zoo3.train --algo dfbt_sac --env HalfCheetah-Delay32-v5 --conf-file hyperparams/dfbt_sac.yml
# The actor acts on DFBT forecasts, so each setting needs the belief checkpoint its env_wrapper names
# (relative to where you run the zoo). Make it with, for example:
#   sb3-dfbt collect --env HalfCheetah-v5 --kind mixed
#   sb3-dfbt pretrain --dataset sb3-dfbt/halfcheetah-mixed-v0 --model dfbt --horizon 32 --out beliefs/HalfCheetah-v5-dfbt-h32.pt
# A missing checkpoint stops training with the exact commands for that setting.
# MuJoCo settings are the paper's (Wu et al., ICML 2025): 1M steps, batch 256, tau 5e-3, gamma 0.99,
# [256, 256], 5000 random steps first, N = 8, critic and entropy learning rate 1e-3, actor 3e-4
# (actor_learning_rate), and 2 actor updates every 2 critic updates (policy_delay 2 with
# policy_delay_mode catch_up, as the authors' code runs it; "skip", SB3's TD3-style delay, gives the actor half).

pendulum: &pendulum
  n_timesteps: !!float 2e4
  policy: MlpPolicy
  learning_rate: !!float 1e-3

mujoco: &mujoco
  n_timesteps: !!float 1e6
  policy: MlpPolicy
  learning_rate: !!float 1e-3
  actor_learning_rate: !!float 3e-4
  policy_delay: 2
  policy_delay_mode: catch_up
  buffer_size: 1000000
  batch_size: 256
  tau: 0.005
  gamma: 0.99
  learning_starts: 5000
  policy_kwargs: "dict(net_arch=[256, 256])"

Pendulum-Delay8-v1:
  <<: *pendulum
  n_steps: 8
  env_wrapper:
    - sb3_dfbt.BeliefObservation:
        belief: beliefs/Pendulum-v1-dfbt-h8.pt

Pendulum-Delay32-v1:
  <<: *pendulum
  n_steps: 8
  env_wrapper:
    - sb3_dfbt.BeliefObservation:
        belief: beliefs/Pendulum-v1-dfbt-h32.pt

Pendulum-Delay128-v1:
  <<: *pendulum
  n_steps: 8
  env_wrapper:
    - sb3_dfbt.BeliefObservation:
        belief: beliefs/Pendulum-v1-dfbt-h128.pt

Pendulum-DelayU1to8-v1:
  <<: *pendulum
  n_steps: 8
  env_wrapper:
    - sb3_dfbt.BeliefObservation:
        belief: beliefs/Pendulum-v1-dfbt-h8.pt

Pendulum-DelayU1to32-v1:
  <<: *pendulum
  n_steps: 8
  env_wrapper:
    - sb3_dfbt.BeliefObservation:
        belief: beliefs/Pendulum-v1-dfbt-h32.pt

Pendulum-DelayU1to128-v1:
  <<: *pendulum
  n_steps: 8
  env_wrapper:
    - sb3_dfbt.BeliefObservation:
        belief: beliefs/Pendulum-v1-dfbt-h128.pt

# The demo's setting ships the winner of the Optuna study benchmarks/results/tuning/pendulum-d16 (40 trials of
# 6000 steps, rl_zoo3.train -optimize): N = 12 with the mixture of the 1..12-step targets and the actor on the
# inputs it acted on. On 5 seeds the study never used it scored 0.93 ± 0.14 against 0.85 ± 0.04 for the config
# it replaces (N = 1, acted, SB3's SAC defaults); see check.md there. Its batch of 1024 and [400, 300] networks
# cost 3.3x the training time per step there (0.062 s against 0.019 s). The paper's settings below keep N = 8.
Pendulum-Delay16-v1:
  <<: *pendulum
  learning_rate: 0.001308159342262921
  actor_learning_rate: 0.0005539717370920638
  gamma: 0.9733822187731392
  batch_size: 1024
  tau: 0.03000008812598715
  train_freq: 7
  gradient_steps: 7
  policy_delay: 2
  n_steps: 12
  n_step_correction: mixture
  actor_input: acted
  policy_kwargs: "dict(net_arch=[400, 300])"
  env_wrapper:
    - sb3_dfbt.BeliefObservation:
        belief: beliefs/Pendulum-v1-dfbt-h16.pt

# U(1, 16): the demo's Δ16 as a range, arrival "independent". Its study (benchmarks/results/tuning/
# pendulum-u1to16-independent) ranked N = 2 with the `cut` target and batch 1024 first, but on 5 unseen
# seeds it tied this config (-114.2 against -115.7; both at delay-free SAC's level), so the cheaper one stays.
Pendulum-DelayU1to16-v1:
  <<: *pendulum
  n_steps: 1
  actor_input: acted
  env_wrapper:
    - sb3_dfbt.BeliefObservation:
        belief: beliefs/Pendulum-v1-dfbt-h16.pt

HalfCheetah-Delay8-v5:
  <<: *mujoco
  n_steps: 8
  env_wrapper:
    - sb3_dfbt.BeliefObservation:
        belief: beliefs/HalfCheetah-v5-dfbt-h8.pt

# Delta 32: its study (benchmarks/results/tuning/halfcheetah-d32) ranked the mixture with N = 15 first at 25k; on 5
# unseen seeds at 50k it led this config on 4 of them and on the mean, within the spread (1758 against 1526, std
# about 800 each), at 2.5x the time per step, so the paper's config stays. The study's report has its entry.
HalfCheetah-Delay32-v5:
  <<: *mujoco
  n_steps: 8
  env_wrapper:
    - sb3_dfbt.BeliefObservation:
        belief: beliefs/HalfCheetah-v5-dfbt-h32.pt

HalfCheetah-Delay128-v5:
  <<: *mujoco
  n_steps: 8
  env_wrapper:
    - sb3_dfbt.BeliefObservation:
        belief: beliefs/HalfCheetah-v5-dfbt-h128.pt

HalfCheetah-DelayU1to8-v5:
  <<: *mujoco
  n_steps: 8
  env_wrapper:
    - sb3_dfbt.BeliefObservation:
        belief: beliefs/HalfCheetah-v5-dfbt-h8.pt

HalfCheetah-DelayU1to32-v5:
  <<: *mujoco
  n_steps: 8
  env_wrapper:
    - sb3_dfbt.BeliefObservation:
        belief: beliefs/HalfCheetah-v5-dfbt-h32.pt

HalfCheetah-DelayU1to128-v5:
  <<: *mujoco
  n_steps: 8
  env_wrapper:
    - sb3_dfbt.BeliefObservation:
        belief: beliefs/HalfCheetah-v5-dfbt-h128.pt

Hopper-Delay8-v5:
  <<: *mujoco
  n_steps: 8
  env_wrapper:
    - sb3_dfbt.BeliefObservation:
        belief: beliefs/Hopper-v5-dfbt-h8.pt

Hopper-Delay32-v5:
  <<: *mujoco
  n_steps: 8
  env_wrapper:
    - sb3_dfbt.BeliefObservation:
        belief: beliefs/Hopper-v5-dfbt-h32.pt

Hopper-Delay128-v5:
  <<: *mujoco
  n_steps: 8
  env_wrapper:
    - sb3_dfbt.BeliefObservation:
        belief: beliefs/Hopper-v5-dfbt-h128.pt

Hopper-DelayU1to8-v5:
  <<: *mujoco
  n_steps: 8
  env_wrapper:
    - sb3_dfbt.BeliefObservation:
        belief: beliefs/Hopper-v5-dfbt-h8.pt

Hopper-DelayU1to32-v5:
  <<: *mujoco
  n_steps: 8
  env_wrapper:
    - sb3_dfbt.BeliefObservation:
        belief: beliefs/Hopper-v5-dfbt-h32.pt

Hopper-DelayU1to128-v5:
  <<: *mujoco
  n_steps: 8
  env_wrapper:
    - sb3_dfbt.BeliefObservation:
        belief: beliefs/Hopper-v5-dfbt-h128.pt

Walker2d-Delay8-v5:
  <<: *mujoco
  n_steps: 8
  env_wrapper:
    - sb3_dfbt.BeliefObservation:
        belief: beliefs/Walker2d-v5-dfbt-h8.pt

Walker2d-Delay32-v5:
  <<: *mujoco
  n_steps: 8
  env_wrapper:
    - sb3_dfbt.BeliefObservation:
        belief: beliefs/Walker2d-v5-dfbt-h32.pt

Walker2d-Delay128-v5:
  <<: *mujoco
  n_steps: 8
  env_wrapper:
    - sb3_dfbt.BeliefObservation:
        belief: beliefs/Walker2d-v5-dfbt-h128.pt

Walker2d-DelayU1to8-v5:
  <<: *mujoco
  n_steps: 8
  env_wrapper:
    - sb3_dfbt.BeliefObservation:
        belief: beliefs/Walker2d-v5-dfbt-h8.pt

Walker2d-DelayU1to32-v5:
  <<: *mujoco
  n_steps: 8
  env_wrapper:
    - sb3_dfbt.BeliefObservation:
        belief: beliefs/Walker2d-v5-dfbt-h32.pt

Walker2d-DelayU1to128-v5:
  <<: *mujoco
  n_steps: 8
  env_wrapper:
    - sb3_dfbt.BeliefObservation:
        belief: beliefs/Walker2d-v5-dfbt-h128.pt
