# Option-Critic (Bacon et al. 2017), the paper's OC row, in the rl-zoo's format.
# The authors' settings where they share them with HIEM (RMSProp 1e-4, batch 64, gamma 0.99,
# train every 100 frames, target copy every 100,000, replay 10,000, epsilon 1 -> 0.1), with
# 4 options, termination regulariser (xi) 0.01 and entropy bonus 0.01 (the usual Option-Critic values).
# buffer_size counts the transitions of all --n-envs envs together, as SB3's does.
ObjectSearch-v0:
  n_timesteps: !!float 5e6
  policy: MultiInputPolicy
  learning_rate: !!float 1e-4
  buffer_size: 10000
  learning_starts: 1000
  batch_size: 64
  gamma: 0.99
  train_freq: 100
  target_update_interval: 100000
  exploration_fraction: 0.1
  exploration_final_eps: 0.1
  n_options: 4
  termination_reg: 0.01
  entropy_coef: 0.01
  max_grad_norm: 40.0
  policy_kwargs: "dict(net_arch=256, history=4)"
