# hiem_sb3.HindsightDQN: the DQN row's network and inputs (HIEM's high-level trunk and a linear head, the last 4
# frames of 10 x 10 maps) with the efficient recipe of hiem-reproduce: 5-step returns, hindsight relabelling over the
# scene's targets, observed-return lower bounds, gamma 0.95, Adam 5e-4, replay ratio 4 on 64 envs (a batch of 64,
# 4 gradient steps per env step), a target copy every 10,000 frames (docs/reproducing.md, "A recipe under which RL learns").
ObjectSearch-v0:
  n_timesteps: !!float 4.5e5
  policy: MultiInputPolicy
  learning_rate: !!float 5e-4
  buffer_size: 200000
  learning_starts: 5000
  batch_size: 64
  gamma: 0.95
  train_freq: 1
  gradient_steps: 4
  target_update_interval: 10000
  exploration_fraction: 0.3
  exploration_final_eps: 0.1
  n_steps: 5
  hindsight_fraction: 0.5
  return_lower_bound: true
  policy_kwargs: "dict(net_arch=128)"
