# HIEM (and its variants hiem-proxy, hiem-low, hiem-term, h-dqn: `hiem-train --algo <variant>` reads
# this file and sets `variant` itself), in the rl-zoo's format: one entry per env id.
#
# The authors' settings (Xin-Ye-1/HIEM, HIEM stage; see REFERENCE.md): RMSProp 1e-4, batch 64,
# gamma 0.99, one update every 100 frames, target copy every 100,000 frames, replay 10,000,
# epsilon 1 -> 0.1, options of at most 25 steps, termination margin 0.005, gradient norm 40,
# 256-unit layers over 10 x 10 maps of the last 4 frames. Their schedules counted episodes
# (10,000 of them); here they are fractions of --frames. buffer_size counts the transitions of all
# --n-envs envs together, as SB3's does.
ObjectSearch-v0:
  n_timesteps: !!float 5e6
  policy: MultiInputPolicy
  learning_rate: !!float 1e-4
  buffer_size: 10000
  learning_starts: 1000
  batch_size: 64
  gamma: 0.99
  train_freq: 100
  gradient_steps: 1
  target_update_interval: 100000
  exploration_fraction: 0.1
  exploration_initial_eps: 1.0
  exploration_final_eps: 0.1
  alpha_fraction: 0.5
  max_option_steps: 25
  termination_margin: 0.005
  max_grad_norm: 40.0
  policy_kwargs: "dict(net_arch=256, resolution=10, history=4)"
