# SB3's A2C on HIEM's inputs (the paper's A3C row, synchronised), with HIEM's trunk
# (hiem_sb3.HIEMTrunkExtractor) over the last `frame_stack` frames: RMSProp 1e-4, 10 steps per
# update (A3C's), gamma 0.99, entropy bonus 0.01, gradient norm 40; use several envs (--n-envs).
ObjectSearch-v0:
  n_timesteps: !!float 5e6
  n_envs: 4
  policy: MultiInputPolicy
  frame_stack: 4
  learning_rate: !!float 1e-4
  n_steps: 10
  gamma: 0.99
  ent_coef: 0.01
  max_grad_norm: 40.0
  policy_kwargs: "dict(features_extractor_kwargs=dict(hidden=256), net_arch=[])"
