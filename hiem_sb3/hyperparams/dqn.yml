# SB3's DQN on HIEM's inputs (hiem_sb3.HIEMTrunkExtractor: HIEM's high-level trunk over the
# segmentation and depth maps of the last `frame_stack` frames), the paper's DQN row, with the
# authors' shared settings (RMSProp 1e-4, batch 64, gamma 0.99, train every 100 frames, target
# copy every 100,000 frames, replay 10,000, epsilon 1 -> 0.1, gradient norm 40).
ObjectSearch-v0:
  n_timesteps: !!float 5e6
  policy: MultiInputPolicy
  frame_stack: 4
  learning_rate: !!float 1e-4
  buffer_size: 10000
  learning_starts: 1000
  batch_size: 64
  gamma: 0.99
  train_freq: 100
  target_update_interval: 100000
  exploration_fraction: 0.1
  exploration_final_eps: 0.1
  max_grad_norm: 40.0
  policy_kwargs: "dict(features_extractor_kwargs=dict(hidden=256), net_arch=[], optimizer_class=RMSprop)"
